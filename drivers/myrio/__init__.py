"""The real NI myRIO-1900 backend: `FpgaDaq` over nifpga (fpga.py) and the on-target service."""
