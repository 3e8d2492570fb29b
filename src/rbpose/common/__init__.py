"""rbpose.common."""
