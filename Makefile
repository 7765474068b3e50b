# The two commands a fresh machine needs (see README):
#   make demo   -- set up the environment (once) and run the demo on built-in synthetic data
#   make test   -- set up the environment (once) and run the test-suite
SHELL := /bin/bash
.PHONY: demo test env

demo:
	@venv=$$(scripts/bootstrap.sh | tail -n1) && "$$venv/bin/mope" demo

test:
	@venv=$$(scripts/bootstrap.sh --test | tail -n1) && "$$venv/bin/python" -m pytest -q tests

env:
	@scripts/bootstrap.sh
