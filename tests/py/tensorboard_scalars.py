"""Prints every scalar TensorBoard reads from an event directory, as JSON {tag: [[step, value], ...]}.

The independent reader for the launch tests: TensorBoard's own EventAccumulator, not quarry's code.
"""
import json
import sys

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

acc = EventAccumulator(sys.argv[1], size_guidance={"scalars": 0})  # 0: keep every event
acc.Reload()
print(json.dumps({tag: [[e.step, e.value] for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}))
