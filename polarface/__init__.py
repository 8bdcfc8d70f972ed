"""polarface: facial appearance capture from polarized smartphone flash images."""

__version__ = "0.1.0"
