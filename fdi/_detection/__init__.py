"""Detection: residuals and their filter, bands and the alarm rule, conformal band
calibration, CUSUM, the isolation decision, the whole detector and its files."""
