"""Datasets: `dataset` is the only reader/writer of the `.npz` format; `sampling` draws training batches."""
