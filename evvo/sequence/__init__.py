"""M3ED-layout sequence I/O: reader, calibration, ground truth, rectification."""
