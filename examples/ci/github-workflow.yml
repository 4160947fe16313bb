# The avatarbench regression gate for a method author's repository (docs/gate.md).
#
# Copy this file to .github/workflows/avatarbench-gate.yml. On every push and pull request it
# installs avatarbench and your method package, runs the `ci` suite (or your own suite file,
# which lists your method beside the references), and compares the run with the baseline
# committed at ci/baseline.json: the job fails on a regression and its summary says what got
# better, worse, new or missing.
#
# Make the baseline once, and again whenever a change is meant to move the numbers (then
# commit it with that change):
#     avatarbench run ci --results results
#     avatarbench gate results --write-baseline ci/baseline.json
# or download the `avatarbench-results` artifact of a CI run and write it from that, so the
# baseline comes from the same kind of machine as the runs it gates.
name: avatarbench gate

on:
  push:
    branches: [main]
  pull_request:

jobs:
  gate:
    runs-on: ubuntu-latest  # two CPU cores: the ci suite is sized for them (about 5 minutes cold)
    timeout-minutes: 30
    env:
      # optional: CPU-only torch wheels, so the install skips 3 GB of CUDA libraries that a
      # runner without a GPU never uses
      PIP_EXTRA_INDEX_URL: https://download.pytorch.org/whl/cpu
    steps:
      - uses: actions/checkout@v4

      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
          cache: pip

      # ~/.cache/avatarbench holds Anny's cache (anny/: ~1.4 GB, about a minute to build) and
      # the data your own suites generate (data/; the ci suite reads the smoke data shipped
      # with avatarbench). Both depend
      # on the avatarbench version your package pins, not on your code; a stale copy is never
      # used (Anny's cache and the data carry their versions and are rebuilt when they differ).
      # Bump the -v1 suffix to start afresh.
      - name: Cache Anny's assets and the generated data
        uses: actions/cache@v4
        with:
          path: ~/.cache/avatarbench
          key: avatarbench-${{ runner.os }}-${{ hashFiles('setup.cfg', 'pyproject.toml', 'requirements*') }}-v1
          restore-keys: avatarbench-${{ runner.os }}-

      - name: Install avatarbench and the method
        run: |
          python -m pip install --upgrade pip
          # your method package (it registers the method under the avatarbench.methods entry
          # point); it pulls avatarbench in. avatarbench is not on the package index: depend on it
          # by its repository, e.g. `avatarbench @ git+<avatarbench's repository URL>@<commit>`.
          # With a copy of avatarbench's requirements.lock beside your setup files, every package
          # that can move a number is pinned, so an upstream release cannot change the numbers
          # between two pull requests (the gate exits 3 naming the package if one did;
          # docs/reproducibility.md in avatarbench).
          if [ -f requirements.lock ]; then pip install -c requirements.lock -e .; else pip install -e .; fi

      - name: Run the ci suite
        # a suite file of your own (your method beside the references) works the same way:
        #   avatarbench run ci/suite.yaml --results results
        # exit 1 (a cell failed) goes on to the gate, which counts the failed cell's values as
        # regressions and says so; exit 2 (bad input, e.g. a suite typo) stops here
        run: avatarbench run ci --results results || [ $? -eq 1 ]

      - name: Gate against the baseline
        run: avatarbench gate results --baseline ci/baseline.json --summary gate.md

      - name: Post the gate's summary
        if: always()  # the summary matters most when the gate failed
        run: |
          if [ -f gate.md ]; then cat gate.md >> "$GITHUB_STEP_SUMMARY"; fi

      - name: Keep the results (to refresh the baseline from)
        if: always()
        uses: actions/upload-artifact@v4
        with:
          name: avatarbench-results
          path: |
            results/runs
            results/scores
            results/timings
            gate.md
          if-no-files-found: ignore
