"""The recorder service: every sample under the configured keys into one MCAP file.

Samples are queued by the Zenoh callback and written by one writer thread, so a slow disk
never blocks the network; nothing is dropped (the queue is unbounded and its depth is
logged). On stop the file is finished (summary and index); a SIGKILL leaves it readable up
to its last complete chunk. Retrieval attempts are written as metadata records.

A write that fails (a full disk, a pulled drive) ends the recording: the recorder says
which file and why, stops queuing (what arrives after is counted as dropped, so memory
does not grow), finishes what it can of the file, and exits with code 1, so that its
liveliness goes and a supervisor sees it.
"""

from __future__ import annotations

import logging
import queue
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from leafbot.config import Config, ConfigError
from leafbot.runtime import ServiceContext
from leafbot.schemas import TrialEvent, decode, keys

from .errors import UsageError
from .reading import KeyFilter
from .writer import SessionWriter

log = logging.getLogger("leafbot.recorder")


class Recorder:
    def __init__(self, writer: SessionWriter, exclude: list[str]) -> None:
        self.writer = writer
        self.exclude = exclude
        self._excluded = KeyFilter(exclude) if exclude else None
        self.queue: queue.SimpleQueue[tuple[str, bytes, int] | None] = queue.SimpleQueue()
        self.received = 0
        self.dropped = 0  # after a failed write
        self.failed: Exception | None = None
        self.attempt_starts: dict[tuple[int, int], dict[str, str]] = {}
        self._thread = threading.Thread(target=self._drain, name="mcap-writer", daemon=True)
        self._thread.start()

    def on_sample(self, sample: zenoh.Sample) -> None:
        self.on_payload(str(sample.key_expr), sample.payload.to_bytes())

    def on_payload(self, key: str, payload: bytes) -> None:
        """Queue one received message for the writer thread (stamped with receive time)."""
        if self._excluded is not None and self._excluded(key):
            return
        self.received += 1
        if self.failed is not None:
            self.dropped += 1
            return
        self.queue.put((key, payload, time.time_ns()))

    def _drain(self) -> None:
        last_flush = time.monotonic()
        while True:
            item = self.queue.get()
            if item is None:
                return
            if self.failed is not None:
                self.dropped += 1
                continue
            key, payload, t_ns = item
            try:
                self.writer.write(key, payload, t_ns)
                if key.endswith("/" + keys.ORCHESTRATOR_EVENTS):
                    self._attempt_metadata(payload)
                if time.monotonic() - last_flush > 0.5:
                    self.writer.flush()
                    last_flush = time.monotonic()
            except Exception as exc:
                self.dropped += 1
                self.failed = exc
                where = self.writer.paths[-1] if self.writer.paths else "the recording"
                log.error(
                    "writing %s failed (%s: %s) after %d messages: the recording ends here",
                    where,
                    type(exc).__name__,
                    exc,
                    self.writer.messages,
                    exc_info=True,
                )

    def _attempt_metadata(self, payload: bytes) -> None:
        """One metadata record per retrieval attempt (candidate, outcome, start, end)."""
        try:
            ev = decode(payload, TrialEvent)
        except Exception:
            return
        k = (ev.trial, ev.attempt)
        if ev.to_state == "CHECK":
            self.attempt_starts[k] = {
                "trial": str(ev.trial),
                "attempt": str(ev.attempt),
                "candidate_id": str(ev.data.get("target_id")),
                "start_ns": str(ev.header.stamp_ns),
            }
        elif k in self.attempt_starts and ev.to_state in ("SELECT", "DONE", "FAULT", "E-STOP"):
            entry = self.attempt_starts.pop(k)
            entry["end_ns"] = str(ev.header.stamp_ns)
            entry["outcome"] = ev.reason
            self.writer.add_metadata("attempt", entry)

    def close(self) -> None:
        self.queue.put(None)
        # (the writer must be done before the file is finished: a slow disk is waited for,
        # and said, while it makes progress; a writer stuck for STUCK_S is left, and the
        # file with it, so that nothing writes to it from two threads)
        last_left, since = self.queue.qsize(), time.monotonic()
        while True:
            self._thread.join(timeout=min(5.0, STUCK_S))
            if not self._thread.is_alive():
                break
            left = self.queue.qsize()
            if left < last_left:
                last_left, since = left, time.monotonic()
            elif time.monotonic() - since > STUCK_S:
                log.error(
                    "the writer made no progress for %.0f s with %d messages to write: the "
                    "file is left unfinished (leafbot mcap recover makes it whole)",
                    STUCK_S, left,
                )  # fmt: skip
                if self.failed is None:
                    self.failed = RuntimeError("writer stuck at shutdown")
                return
            log.warning("finishing the recording: %d messages still to write", left)
        try:
            for entry in self.attempt_starts.values():  # attempts the recording cut short
                entry["end_ns"] = str(time.time_ns())
                entry["outcome"] = "unfinished (recording stopped)"
                self.writer.add_metadata("attempt", entry)
            self.attempt_starts.clear()
            self.writer.close()
        except Exception as exc:
            if self.failed is None:
                self.failed = exc
            log.error("finishing the recording failed: %s: %s", type(exc).__name__, exc)


#: How long the shutdown waits for a writer that makes no progress at all.
STUCK_S = 30.0


def output_path(out: str | Path) -> Path:
    """Where the recording goes: `out`, or `out`/session.mcap for a folder; a file that is
    there already gets a timestamp in its new name (nothing is overwritten)."""
    path = Path(out)
    if path.is_dir():
        path = path / "session.mcap"
    if path.exists():
        path = path.with_name(f"{path.stem}-{time.strftime('%Y%m%d-%H%M%S')}{path.suffix}")
    return path


def check_config(config: Config) -> None:
    """Raise `ConfigError` for key expressions that are not Zenoh's or an output folder that
    cannot be written (before the session opens, and before an empty file is left)."""
    cfg = config.recorder
    try:
        KeyFilter(cfg.keys, cfg.exclude)
    except UsageError as exc:
        raise ConfigError(f"recorder.keys / recorder.exclude: {exc}") from exc
    folder = output_path(cfg.out).parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"recorder.out: cannot make the folder {folder}: {exc}") from exc
    try:  # (a real file: permission bits say nothing to root, nor of /proc)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise ConfigError(f"recorder.out: cannot write in {folder}: {exc}") from exc


def run(ctx: ServiceContext) -> None:
    cfg = ctx.config.recorder
    out = output_path(cfg.out)
    writer = SessionWriter(
        out,
        robot=ctx.config.robot,
        compression=cfg.compression,
        chunk_size_bytes=cfg.chunk_size_bytes,
        config=ctx.config.to_dict(),
        # (optional settings: absent from older configurations)
        split_size_bytes=cfg.split_size_bytes,
        split_duration_s=cfg.split_duration_s,
    )
    rec = Recorder(writer, list(cfg.exclude))
    for pattern in cfg.keys:
        ctx.bus.subscribe_raw(pattern, rec.on_sample)
    ctx.bus.declare_alive()
    log.info("recording %s to %s", ", ".join(cfg.keys), out)
    try:
        while not ctx.stop.wait(1.0) and rec.failed is None:
            log.debug("received %d, written %d", rec.received, writer.messages)
    finally:
        ctx.bus.close()  # stop the callbacks before the writer closes
        rec.close()
        log.info(
            "received %d, wrote %d messages (%.1f MB) to %s%s",
            rec.received,
            writer.messages,
            writer.bytes / 1e6,
            ", ".join(str(p) for p in writer.paths),
            f"; dropped {rec.dropped} after a failed write" if rec.failed is not None else "",
        )
    if rec.failed is not None:
        raise SystemExit(1)
