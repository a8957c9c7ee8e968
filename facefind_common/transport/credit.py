"""The learner's ingest credit, read the one way every sender of transitions reads it.

A learner's Stats carry `wanted_transitions` (inserts it can use in the next few seconds), `inserted` (what
it has taken in) and `actors_live`. A sender may step or send while the steps it has spent since the latest
reading stay below its credit: (wanted - inserted) / share - pending, where `share` is the number of live
actors for an actor (they split the credit) and 1 for a replay feeding alone, and `pending` is what this
sender has produced that the learner's `inserted` cannot count yet (an actor: stepped and not shipped; a
replay: sent and not yet inserted). Without `pending` each reading would grant the same steps again.

Used by runtime.actor.Actor.throttled and ops.replaytool.LearnerCredit (which add the waiting: start-up
allowance, liveliness, timeouts).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


class IngestCredit:
    """`read(values, pending)` takes one learner Stats reading; `allows()` while the steps given to `spend`
    since then stay below the credit. `split`: divide by the learner's `actors_live` (actors) or not (replay)."""

    def __init__(self, split: bool = True):
        self.split = split
        self.credit: float | None = None  # None: no reading yet
        self.spent = 0  # steps since the latest reading

    @staticmethod
    def carries_credit(values: Mapping[str, Any]) -> bool:
        return "wanted_transitions" in values and "inserted" in values

    def read(self, values: Mapping[str, Any], pending: float = 0) -> bool:
        """Takes a reading from a learner's Stats values; False (nothing changes) if they carry no credit."""
        if not self.carries_credit(values):
            return False
        share = max(1, int(values.get("actors_live", 1)) or 1) if self.split else 1
        self.credit = (float(values["wanted_transitions"]) - float(values["inserted"])) / share - pending
        self.spent = 0
        return True

    def allows(self) -> bool:
        return self.credit is not None and self.spent < self.credit

    def spend(self, n_steps: int = 1) -> None:
        self.spent += n_steps
