# The same as .ci/run, on GitHub: ruff, the tests, then the fast regression benchmarks judged
# against the committed baseline (docs/ci.md), with the comparison table in the job summary.
name: CI

on:
  push:
  pull_request:
  workflow_dispatch:

permissions:
  contents: read

jobs:
  test:
    runs-on: ubuntu-latest
    timeout-minutes: 40
    steps:
      - uses: actions/checkout@v4

      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
          cache: pip
          cache-dependency-path: |
            pyproject.toml
            reports/constraints.txt

      - name: Install offbench with its test extra
        # The extra index serves CPU-only torch wheels: the same torch without gigabytes of CUDA
        # libraries that a CPU-only runner never loads.
        run: |
          python -m pip install --upgrade pip
          pip install -e ".[test]" -c reports/constraints.txt --extra-index-url https://download.pytorch.org/whl/cpu

      - name: Lint
        run: ruff check --output-format=github .

      - name: Tests
        # The tests' caches go to one directory that the regression benchmarks read after them.
        env:
          OFFBENCH_TEST_CACHE_DIR: ${{ github.workspace }}/.benchmarks/cache
        run: python -m pytest

      - name: Fast regression benchmarks
        env:
          OFFBENCH_CACHE_DIR: ${{ github.workspace }}/.benchmarks/cache/offbench
        run: |
          mkdir -p .benchmarks
          python -m pytest benchmarks/regression/test_speed.py -q --benchmark-json=.benchmarks/ci-fast.json

      - name: Compare with the baseline
        run: python -m benchmarks.regression.compare .benchmarks/ci-fast.json --markdown "$GITHUB_STEP_SUMMARY"

      - name: Keep the benchmark results
        # Download this artifact and run the compare step with --update on it to take a baseline
        # from GitHub's machines.
        if: always()
        uses: actions/upload-artifact@v4
        with:
          name: regression-benchmarks
          path: .benchmarks/ci-fast.json
          if-no-files-found: ignore
