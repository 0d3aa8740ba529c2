"""The last accepted pose of each camera sequence (`session` id), so that its next photo is matched
to the database images near it; the oldest sessions are forgotten past a bound."""

from __future__ import annotations

import re
import threading
from collections import OrderedDict

import numpy as np

SESSION_ID = re.compile(r"[A-Za-z0-9_.-]{1,64}")


class Sessions:
    """{session id: (R, t)} of the last accepted pose, at most `max_sessions` (least recently used
    forgotten first)."""

    def __init__(self, max_sessions: int = 1024) -> None:
        self.max_sessions = max_sessions
        self._poses: OrderedDict[str, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, session: str) -> tuple[np.ndarray, np.ndarray] | None:
        with self._lock:
            pose = self._poses.get(session)
            if pose is not None:
                self._poses.move_to_end(session)
            return pose

    def put(self, session: str, R: np.ndarray, t: np.ndarray) -> None:
        with self._lock:
            self._poses[session] = (R, t)
            self._poses.move_to_end(session)
            while len(self._poses) > self.max_sessions:
                self._poses.popitem(last=False)

    def __len__(self) -> int:
        return len(self._poses)


def valid_session(value: str) -> bool:
    return bool(SESSION_ID.fullmatch(value))
