"""Offline jobs, no bus: fetch assets, import objects, write synthetic datasets, train encoders, build codebooks,
report on model folders."""
