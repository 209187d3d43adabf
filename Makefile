# Two commands do everything on a fresh machine with nothing but python3:
#   make demo   creates .venv, installs opal, runs the quick reproduction (every section) into out/report
#   make test   creates .venv, installs opal with its test extras, runs the tests
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test venv clean constraints

# constraints.txt pins the versions the checks last passed with (pyproject.toml holds the ranges)
$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/opal evaluate --quick --out out/report --force

test: $(STAMP)
	$(BIN)/python -m pytest -q

# re-pin to the newest releases pyproject.toml admits (then run make test before committing)
constraints:
	rm -rf $(VENV)-fresh
	$(PYTHON) -m venv $(VENV)-fresh
	$(VENV)-fresh/bin/python -m pip install --quiet --upgrade pip
	$(VENV)-fresh/bin/python -m pip install --quiet -e '.[test]'
	{ sed -n '1,3p' constraints.txt; $(VENV)-fresh/bin/python -m pip freeze --exclude-editable --all; } > constraints.txt.new
	mv constraints.txt.new constraints.txt
	rm -rf $(VENV)-fresh

clean:
	rm -rf $(VENV) $(VENV)-fresh out build *.egg-info
