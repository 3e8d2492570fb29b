"""rbpose.services."""
