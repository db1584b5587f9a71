# The README's two commands: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# CPU build of torch that lies on this kind of machine (pyproject keeps torch>=2.3 for users).
TORCH_PIN ?= torch==2.13.0
# the tested version of every dependency (pyproject.toml keeps wide ranges); CONSTRAINTS= to install without it
CONSTRAINTS ?= constraints.txt
CONSTRAINT_ARGS := $(if $(CONSTRAINTS),-c $(CONSTRAINTS))
STAMP := $(VENV)/.installed

.PHONY: venv test demo lint datasets configs clean

venv: $(STAMP)

$(STAMP): pyproject.toml $(CONSTRAINTS)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade pip
	$(PY) -m pip install $(CONSTRAINT_ARGS) "$(TORCH_PIN)"
	$(PY) -m pip install $(CONSTRAINT_ARGS) -e ".[test,ray,stats]"
	touch $(STAMP)

# pytest exits 5 when it collected no test: that is a failure here, not a pass.
test: $(STAMP)
	$(PY) -m pytest $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests"; exit 1; fi; exit $$rc

lint: $(STAMP)
	$(VENV)/bin/ruff check sb3_active tests benchmarks

demo: $(STAMP)
	$(VENV)/bin/sb3-active run zoo_configs/demo.yml

# refresh the copy of zoo_configs/*.yml that the wheel ships (sb3_active/configs/)
configs:
	rm -f sb3_active/configs/*.yml
	cp zoo_configs/*.yml sb3_active/configs/

datasets: $(STAMP)
	bash benchmarks/make_datasets.sh

clean:
	rm -rf $(VENV) .pytest_cache
