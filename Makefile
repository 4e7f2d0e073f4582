# The two quickstart commands. Each one sets up .venv first (scripts/setup.sh).
.PHONY: demo test lint

demo:
	@scripts/setup.sh
	@.venv/bin/tacimag demo

test:
	@scripts/setup.sh
	@.venv/bin/python -m pytest -q --durations=15

lint:
	@scripts/setup.sh
	@.venv/bin/ruff check .
