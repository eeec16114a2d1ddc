"""Running work: the job runner (a process pool or Ray tasks) and the conversion run built on it."""
