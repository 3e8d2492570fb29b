"""rbpose.aae."""
