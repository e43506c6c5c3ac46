"""Dataset building: recipe -> simulated expert episodes -> cleaned, normalised LeRobot v3.0 dataset.

One module per concern (as LeRobot's datasets package):
  recipe    RecipeConfig / SuiteConfig (draccus) and their parsing, with errors that name field, value, allowed
  build     `armdata build`: parallel, deterministic, resumable simulation; cleaning; write; validate; rename
  staging   finished episodes saved atomically while a build runs (what makes resume work)
  stats     LeRobot-style feature stats (numpy only, computed in the workers)
  video     frames -> AV1 mp4 with LeRobot's encoder settings; image stats (no lerobot import: runs in workers)
  layout    which feature holds what (LeRobot's conventions), the format check every loader runs
  writer    the pyarrow v3.0 writer (data, meta/episodes, tasks, info, stats, videos, card)
  validate  `armdata validate`: every on-disk invariant, every problem reported
  migrate   `armdata migrate`: a dataset of the older layout (armdata/1) rewritten in the current one
  merge     `armdata merge`: the shards of a sharded build joined into the whole dataset
  inspect   `armdata inspect`: raw vs cleaned box plots (paper Figure 1) and the cleaning summary
The cleaning stage itself is `armdata.cleaning` (policies use it at run time too).
"""
