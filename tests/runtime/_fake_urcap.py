"""A fake Robotiq URCap gripper server on 127.0.0.1, speaking the socket protocol's bytes.

``SET <VAR> <n> ...\\n`` -> ``ack``, ``GET <VAR>\\n`` -> ``<VAR> <n>`` (newline or not, ``newline``), with a
2F-85's register behaviour: ``ACT 0`` resets (``STA`` 0), ``ACT 1`` activates (``STA`` 1 for
``activation_reads`` reads of ``STA``, then 3); a position request with ``GTO 1`` on an active gripper is
echoed in ``PRE`` and the fingers move for ``motion_reads`` reads of ``OBJ`` (``OBJ`` 0), then rest at the
request (``OBJ`` 3) or, when ``object_at`` lies on their way, at ``object_at`` (``OBJ`` 1 opening, 2
closing); ``object_opening`` (default) puts the object only on the opening way, as a mug's inner wall is
for fingers closed in its cavity. ``misbehave`` maps a command line (e.g. ``"GET OBJ"``) to what happens
once it arrives after ``misbehave_after`` earlier occurrences: ``"silent"`` (no reply), ``"garbage"`` (a
binary reply), ``"close"`` (the connection closes), or any other string sent as the reply. ``lines`` records
every command line received; ``split`` sends each reply in two TCP segments.
"""

from __future__ import annotations

import socket
import threading
import time


class FakeURCap:
    def __init__(
        self,
        *,
        active=False,
        activation_reads=2,
        motion_reads=2,
        object_at=None,
        newline=False,
        misbehave=None,
        misbehave_after=0,
        split=False,
        stuck_activating=False,
        object_opening=True,
    ):
        self.regs = {
            "ACT": 0,
            "ATR": 0,
            "GTO": 0,
            "POS": 0,
            "SPE": 0,
            "FOR": 0,
            "STA": 0,
            "PRE": 0,
            "OBJ": 0,
            "FLT": 0,
        }
        if active:
            self.regs.update(ACT=1, STA=3, POS=255, PRE=255, OBJ=3, GTO=1)
        self.activation_reads, self.motion_reads, self.object_at = activation_reads, motion_reads, object_at
        self.newline, self.split, self.stuck, self.object_opening = (
            newline,
            split,
            stuck_activating,
            object_opening,
        )
        self.misbehave, self.misbehave_after = dict(misbehave or {}), misbehave_after
        self.lines: list[str] = []
        self._seen: dict[str, int] = {}
        self._activating = 0
        self._moving = 0
        self._target = None
        self._server = socket.create_server(("127.0.0.1", 0))
        self._server.settimeout(0.05)
        self.port = self._server.getsockname()[1]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._server.close()
        self._thread.join(timeout=2.0)

    def __enter__(self) -> FakeURCap:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- server --------------------------------------------------------------------------------------
    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._server.accept()
            except (TimeoutError, OSError):
                continue
            with conn:
                self._serve_connection(conn)

    def _serve_connection(self, conn: socket.socket) -> None:
        conn.settimeout(0.05)
        buf = b""
        while not self._stop.is_set():
            try:
                chunk = conn.recv(1024)
            except TimeoutError:
                continue
            except OSError:
                return
            if not chunk:
                return
            buf += chunk
            while b"\n" in buf:
                raw, buf = buf.split(b"\n", 1)
                line = raw.decode("ascii").strip()
                self.lines.append(line)
                n = self._seen.get(line, 0)
                self._seen[line] = n + 1
                action = self.misbehave.get(line) if n >= self.misbehave_after else None
                if action == "close":
                    return
                if action == "silent":
                    continue
                if action == "garbage":
                    reply = b"\x15\xfe#?!"
                elif action is not None:
                    reply = action.encode("ascii")
                else:
                    reply = self._answer(line).encode("ascii")
                if self.newline:
                    reply += b"\n"
                try:
                    if self.split and len(reply) > 1:
                        conn.sendall(reply[:1])
                        time.sleep(0.02)
                        conn.sendall(reply[1:])
                    else:
                        conn.sendall(reply)
                except OSError:
                    return

    # -- registers -----------------------------------------------------------------------------------
    def _answer(self, line: str) -> str:
        words = line.split()
        if len(words) >= 3 and words[0] == "SET" and len(words) % 2 == 1:
            self._set(dict(zip(words[1::2], (int(v) for v in words[2::2]), strict=True)))
            return "ack"
        if len(words) == 2 and words[0] == "GET" and words[1] in self.regs:
            return f"{words[1]} {self._get(words[1])}"
        return "?"

    def _set(self, values: dict) -> None:
        r = self.regs
        for k, v in values.items():
            if k == "POS":
                self._target = v
            else:
                r[k] = v
        if values.get("ACT") == 0:
            r.update(STA=0, GTO=0, OBJ=0)
        if values.get("ACT") == 1 and r["STA"] == 0:
            r["STA"], self._activating = 1, self.activation_reads
        if r["GTO"] == 1 and r["STA"] == 3 and self._target is not None and "POS" in values:
            r["PRE"], r["OBJ"], self._moving = self._target, 0, self.motion_reads

    def _get(self, var: str) -> int:
        r = self.regs
        if var == "STA" and r["STA"] == 1 and not self.stuck:
            self._activating -= 1
            if self._activating <= 0:
                r["STA"] = 3
        if var == "OBJ" and self._moving > 0:
            self._moving -= 1
            if self._moving == 0:
                self._arrive()
        return r[var]

    def _arrive(self) -> None:
        r, target, start = self.regs, self._target, self.regs["POS"]
        lo, hi = sorted((start, target))
        blocked = self.object_at is not None and lo < self.object_at < hi
        if blocked and (target < start or not self.object_opening):
            r["POS"], r["OBJ"] = self.object_at, (1 if target < start else 2)
        else:
            r["POS"], r["OBJ"] = target, 3
