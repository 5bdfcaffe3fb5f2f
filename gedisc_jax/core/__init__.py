"""The jitted pipeline, stage by stage in data-flow order: networks → normalization → rollout → buffer →
advantage → batch_filter → objectives → update, joined by ``train.Trainer`` (one iteration, blocks, chunks)
and ``evaluation``; ``parts`` names the pluggable pieces each algorithm is built from. Nothing here touches
files or the host besides env callbacks."""
