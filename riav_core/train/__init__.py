"""Training RIAV-MVS: the paper's objective, a trainer for CPU / CUDA / torchrun, and its command line."""
