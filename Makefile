# The two commands a fresh machine needs: `make demo` and `make test` (see README.md).
.PHONY: demo test setup setup-dev

setup:
	scripts/setup.sh

setup-dev:
	scripts/setup.sh dev,train

demo: setup
	.venv/bin/animaface demo --out out/demo.mp4

test: setup-dev
	.venv/bin/python -m pytest -n 2 --dist worksteal -m "not realtime and not emulated"
	.venv/bin/python -m pytest -n 2 --dist worksteal -m "emulated and not render and not realtime"
	.venv/bin/python -m pytest -m "realtime or (emulated and render)"
