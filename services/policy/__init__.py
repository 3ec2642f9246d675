"""Policies trained on WANDA datasets, to judge the data by what it teaches (closed loop: evaluation)."""
