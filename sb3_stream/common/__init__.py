"""Shared parts of the stream-x algorithms: optimizers, initialization, layers, normalization, base loop."""
