"""Operator tools that talk to a running deployment over the bus: start tracks (``track``), watch poses
(``watch``), overlay them (``view``), evaluate on a dataset (``eval``) and load-test (``load``)."""
