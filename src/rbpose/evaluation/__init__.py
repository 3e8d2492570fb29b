"""rbpose.evaluation."""
