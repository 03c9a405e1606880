"""Developer tools outside the wheel: env benchmarks, the backend cross-check and the env demo (run from the repo
root: ``python -m benchmarks.<name>``)."""
