"""The learning stage (data campaigns, training, evaluation) and the zenoh learning-loop tools."""
