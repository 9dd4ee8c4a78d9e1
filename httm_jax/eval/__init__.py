"""Evaluation of reconstructions against public datasets: loaders, protocols and their metrics."""
