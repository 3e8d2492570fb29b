"""rbpose.filter_worker."""
