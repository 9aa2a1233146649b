"""The experiments: closed-loop evaluation under latency (:mod:`~faster.studies.evaluation`,
``faster eval``), the demo (:mod:`~faster.studies.demo` with its video,
:mod:`~faster.studies.video`), the pilot study (:mod:`~faster.studies.pilot`, ``faster study``),
open-loop error (:mod:`~faster.studies.openloop`) and the schedule demo
(:mod:`~faster.studies.schedule_demo`)."""
