"""Training data: simulated scenes, goals, ground-truth labellers and the shard format."""
