"""Whole-body motion planning: navigation, arm approach, object-relative replay."""
