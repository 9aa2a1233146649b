"""Training: the demonstration format (:mod:`~faster.training.data`), mixed-schedule training
with action-prefix conditioning (:mod:`~faster.training.train`, Alg. 1) and on-policy
aggregation with the scripted expert as labeler (:mod:`~faster.training.dagger`)."""
