# The example method beside the bare body, on the smoke data (a few minutes on two cores).
name: grown-body
description: The example method grown-body beside body-lbs.
dataset: {name: synthetic-cape, preset: smoke, seed: 0, source: shipped}
protocol: metaavatar-cape-v1
methods:
  - {name: grown-body, preset: smoke}
  - {name: body-lbs, preset: smoke}
budgets: [all]
seeds: [0]
eval_splits: [interpolation, extrapolation]
tables:
  - {name: main, title: grown-body vs body-lbs, rows: method, columns: split, metrics: [chamfer_cm, p2s_cm, iou]}
