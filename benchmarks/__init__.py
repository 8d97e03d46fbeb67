"""Benchmark scripts: run one as `python benchmarks/<name>.py` (it puts the
checkout on sys.path itself) or `python -m benchmarks.<name>` from the checkout
root. Imported as a package (`from benchmarks import streams`), a module edits
no sys.path: the tests find the checkout root through pyproject.toml
([tool.pytest.ini_options] pythonpath)."""
