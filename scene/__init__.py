"""rbpose.scene."""
