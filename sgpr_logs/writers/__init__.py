"""Output formats: the only modules that know CSV, MCAP channels and g2o."""
