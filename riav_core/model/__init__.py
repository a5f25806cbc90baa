"""The RIAV-MVS network, one module per block of the paper, and loading its weights."""
