"""dcc-swarm's live display of the episode, from the simulator's EpisodeStatus.

``lines`` prints one line per step (for logs and pipes); ``bar`` keeps one line on a terminal (tqdm) that
shows the start-up wait, then the step against the step limit, agents on goal and the requests so far.
"""

from __future__ import annotations

import sys

from tqdm import tqdm

PROGRESS_MODES = ("auto", "bar", "lines", "none")


def resolve_mode(mode: str) -> str:
    """``auto``: a bar on a terminal, lines otherwise (a bar's carriage returns garble a log file)."""
    if mode == "auto":
        return "bar" if sys.stdout.isatty() else "lines"
    return mode


class EpisodeProgress:
    def __init__(self, mode: str) -> None:
        self.mode = resolve_mode(mode)
        self._bar: tqdm | None = None
        self._episode = -1
        self._last_step = -1
        if self.mode == "bar":  # until the first step: how long the swarm has been matching
            self._bar = tqdm(total=None, desc="dcc-swarm: matching the agents and their peers",
                             bar_format="{desc} {elapsed}", file=sys.stdout, dynamic_ncols=True)

    def tick(self) -> None:
        """Called from the launcher's loop: keeps the elapsed time of the start-up wait moving."""
        if self._bar is not None and self._episode < 0:  # before the first step
            self._bar.refresh()

    def step(self, episode_id: int, step: int, max_steps: int, on_goal: int, num_agents: int, requests: int,
             episode_requests: int, lost: list[int]) -> None:
        new_episode = episode_id != self._episode
        if self.mode == "none" or (not new_episode and step == self._last_step):
            return  # the status is latched: a late joiner or a re-send repeats the last step
        self._episode, self._last_step = episode_id, step
        extra = f" | lost {lost}" if lost else ""
        if self.mode == "lines":
            print(f"step {step:4d} | on goal {on_goal:3d}/{num_agents} | requests {requests:4d}{extra}", flush=True)
            return
        if new_episode or self._bar is None:  # a new episode gets a fresh bar against its step limit
            if self._bar is not None:
                self._bar.close()
            self._bar = tqdm(total=max_steps, unit="step", file=sys.stdout, dynamic_ncols=True,
                             bar_format="episode {bar:20} {desc} | {elapsed}, {rate_fmt}")
        assert self._bar is not None
        self._bar.n = step + 1
        self._bar.set_description_str(f"step {step + 1}/{max_steps} | on goal {on_goal}/{num_agents} | "
                                      f"requests {episode_requests}{extra}", refresh=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
