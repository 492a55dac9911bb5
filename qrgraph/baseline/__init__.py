"""The founding paper's per-frame method, kept as the baseline every gain is measured against."""
