"""rbpose.client."""
