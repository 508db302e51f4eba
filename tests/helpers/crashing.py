"""A policy whose worker process dies on its first step, the first ``crashes`` times: a native crash."""

import os
from pathlib import Path

from nolo.evaluation.policies import RandomPolicy


class CrashingPolicy(RandomPolicy):
    def __init__(self, marker: str, crashes: int = 1, seed: int = 0):
        super().__init__(seed=seed)
        self.marker, self.crashes = Path(marker), int(crashes)

    def act(self, observation):
        done = int(self.marker.read_text()) if self.marker.exists() else 0
        if done < self.crashes:
            self.marker.write_text(str(done + 1))
            os._exit(134)  # as a worker aborted by a heap error would
        return super().act(observation)
