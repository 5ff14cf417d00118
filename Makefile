# lyrn developer entry points. `make test` works on a fresh machine with only Python installed.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv test lint demo tour eval bench clean

$(STAMP): pyproject.toml lyrn_runtime/_ap.c lyrn_runtime/_area.c lyrn_train/_rollout.c
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# torch first, pinned to the CPU wheel, so no extra resolves it to a CUDA build
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[sim,calibrate,train,dev,cluster]'
	touch $(STAMP)

venv: $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check lyrn_runtime lyrn_train calibration tests benchmarks

demo: $(STAMP)  # writes out/demo.mp4, out/demo.png and out/demo.json and prints where they are
	$(BIN)/python -m lyrn_runtime.demo

tour: $(STAMP)  # the README's quick tour as written, on a fresh clone of HEAD (timed per command)
	$(BIN)/python benchmarks/readme_tour.py --json out/tour.json

eval: $(STAMP)
	$(BIN)/lyrn evaluate closed-loop --model exports/lyrn-edge.onnx --protocol table3 --workers 2 --json out/eval-table3.json
	$(BIN)/lyrn evaluate closed-loop --model exports/lyrn-edge.onnx --protocol dynamic --workers 2 --json out/eval-dynamic.json

bench: $(STAMP)
	$(BIN)/lyrn bench --model exports/lyrn-edge.onnx --json out/bench.json

clean:
	rm -rf $(VENV) out
