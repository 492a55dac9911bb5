"""Metrics, comparisons and reports: trajectory and landmark map evaluation."""
