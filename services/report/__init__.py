"""The job report: measured cost table, yield and failure causes, CSE coverage, datasets, previews."""
