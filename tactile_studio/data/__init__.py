"""Episodes on disk and as tensors: the format, the collector, the training windows."""
