# The two quickstart commands. Each one sets up .venv first (scripts/setup.sh).
.PHONY: demo test test-slow lint

demo:
	@scripts/setup.sh
	@.venv/bin/tacimag demo

# CI runs `make test` (under 15 minutes on 2 cores); the tests marked slow
# (a policy trained to replay its demonstrations, whole studies killed and
# resumed: ~7 minutes more) run with `make test-slow`.
test:
	@scripts/setup.sh
	@.venv/bin/python -m pytest -q -m "not slow" --durations=15

test-slow:
	@scripts/setup.sh
	@.venv/bin/python -m pytest -q -m slow --durations=15

lint:
	@scripts/setup.sh
	@.venv/bin/ruff check .
