"""mope.bench: does the paper hold on our data? ``mope bench`` and ``mope report``.

``mope bench --out RUN_DIR [--quick] [--tables I,II,III,IV,V,VI] [--seeds 3] [--jobs N]
[--ray ADDRESS] [--tum DIR ...] [--bonn DIR ...] [--wild DIR ...]`` runs sequences x methods x
seeds and writes RUN_DIR/tables/ (CSV, JSON, markdown) shaped like the paper's Tables I-VI, plus
a "claims" table with a verdict per claim. ``mope report RUN_DIR`` writes RUN_DIR/report/index.html.

* Suites (:mod:`mope.bench.suite`): every ``mope synth`` scenario (generated on demand, cached in
  RUN_DIR/data, one sequence per seed), plus real TUM / Bonn / Wild-SLAM folders. Methods: MoPe
  and the memoryless baseline, always side by side; the OpenCV RGB-D odometry peers
  (:mod:`mope.bench.odometry_cv`) with and without ground-truth masks; the ablation rows and the
  tau_ins sweep on stop_and_go and linger.
* Runs (:mod:`mope.bench.runner`): RUN_DIR/runs/<sequence>/<method>/seed<k>/ with ``done.json``
  written last; finished runs are skipped, failed ones (``failed.json``) retried. Backends:
  local processes (``--jobs``) or Ray (``--ray``; ``pip install 'mope[ray]'``).
* Tables (:mod:`mope.bench.tables`): mean ± sample std over seeds; "within noise" is a two-sided
  Welch t-test with p >= 0.05 (``NOISE_RULE``).

Ray: tested here with a local Ray instance (ray 2.61) when ray is installed; the test
environment does not install it by default (81 MB wheel, 246 MB installed), so there the Ray
test is skipped with its reason and the Ray task body (run into a temporary folder, return it
packed, unpack on the driver) is tested through the local path. Not tested: a multi-node
cluster (nodes need ``mope`` installed, and real datasets at the same path on every node;
synthetic data is regenerated on a node that lacks it).
"""
