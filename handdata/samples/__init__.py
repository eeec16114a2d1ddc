"""Writers of tiny raw datasets in each source's real on-disk layout (tests, benchmarks, demo)."""
