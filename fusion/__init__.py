"""Pure computation on arrays: polarization, calibration, projection, fusion, metrics."""
