"""Monte Carlo campaigns over scenario suites: ``morph-gcs campaign`` (docs/campaigns.md).

- :mod:`.cells`: the cells (scenario x seed x airframe x controller), their store keys;
- :mod:`.store`: one crash-safe JSON file per finished cell, so a rerun skips it;
- :mod:`.engines`, :mod:`.ray_engine`: in this process, a pool of warm workers, or Ray tasks;
- :mod:`.runner`: flies what the store lacks, learning the variant models first (:mod:`.models`);
- :mod:`.flight`: the binding to the scenarios and their flight function (a parameter of the rest);
- :mod:`.stats`, :mod:`.analysis`: the statistics; :mod:`.report`, :mod:`.plots`: what a user reads;
- :mod:`.campaign`: all of it for one plan; :mod:`.commands`: the command line.
"""
