"""PostgreSQL LISTEN on a dedicated connection (never a pooled one: a pooler in transaction
mode would drop it), delivering each NOTIFY to a callback on this thread. Notifications only
wake; whoever is woken reads the table, so one lost while reconnecting costs a poll interval."""
from __future__ import annotations

import logging
import threading
from typing import Callable

from sqlalchemy.engine import URL

log = logging.getLogger("lecture.queue")


def conninfo(url: URL) -> str:
    """libpq's form of a SQLAlchemy ``postgresql+psycopg://`` URL."""
    return url.set(drivername="postgresql").render_as_string(hide_password=False)


class Listener:
    def __init__(self, url: URL, channels: list[str], callback: Callable[[str, str], None]):
        self.dsn = conninfo(url)
        self.channels = channels
        self.callback = callback
        self._stopped = threading.Event()
        self._thread = threading.Thread(target=self._run, name="pg-listen", daemon=True)
        self._conn = None

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stopped.set()

    def _run(self) -> None:
        import psycopg
        while not self._stopped.is_set():
            try:
                with psycopg.connect(self.dsn, autocommit=True) as conn:
                    for channel in self.channels:
                        conn.execute(f'LISTEN "{channel}"')
                    while not self._stopped.is_set():
                        for note in conn.notifies(timeout=1.0):
                            self.callback(note.channel, note.payload)
            except Exception:  # noqa: BLE001 - the server restarting: reconnect
                if self._stopped.is_set():
                    return
                log.warning("LISTEN connection lost; reconnecting", exc_info=True)
                self._stopped.wait(1.0)
