"""The learning stage: DAIML training (torch), model bundles, and the runtime model (numpy)."""
