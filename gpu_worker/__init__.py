"""rbpose.gpu_worker."""
