"""A strict reader of Vector ASC (ASCII logging format) files of a classic CAN bus, written
from the format as CANoe/CANalyzer write it and sharing no code with python-can's `can.io.asc`:
the second reader of the .asc logs in test_can_logs.py, always there (can-utils' asc2log,
the other one, is a system package and only a cross-check where it is installed).

Layout as read here (one record per line; `//` lines are comments anywhere):
- header: `date <weekday> <month> <day> <hh:mm:ss[.mmm]> [am|pm] <year>`, then
  `base hex|dec  timestamps absolute|relative`, then optionally `internal events logged` or
  `no internal events logged`;
- `Begin Triggerblock <date>`, the events, `End TriggerBlock`, nothing after it;
- an event starts with its time in seconds (from the start of the measurement with
  `timestamps absolute`, from the event before with `timestamps relative`):
  - `<t> Start of measurement`;
  - a data frame: `<t> <channel> <id>[x] Rx|Tx d <dlc> <dlc data bytes>`, optionally followed
    by CANoe's `Length = <ns> BitCount = <n> ID = <id>[x]` fields;
  - a remote frame: `<t> <channel> <id>[x] Rx|Tx r [<dlc>]`;
  channel 1-based, id and data bytes in the header's base (`x`: a 29-bit id).
Anything else (error frames, CAN FD, statistics, unknown lines) is refused with its line
number: the bus this suite logs carries classic frames only, so any other line is a defect.
"""

from __future__ import annotations

import re
from datetime import datetime
from pathlib import Path

Frame = tuple[float, int, bytes, int]  # (seconds from the start, id, data, channel 0-based)

DATE = re.compile(
    r"(?P<wd>[A-Z][a-z]{2}) (?P<mon>[A-Z][a-z]{2}) +(?P<day>\d{1,2}) "
    r"(?P<time>\d{1,2}:\d{2}:\d{2})(?:\.(?P<ms>\d{1,3}))?(?: (?P<ampm>am|pm))? (?P<year>\d{4})"
)
BASE = re.compile(r"base (?P<base>hex|dec) +timestamps (?P<ts>absolute|relative)")
TIME = r"(?P<t>\d+\.\d+)"
START = re.compile(TIME + r" +Start of measurement")
CANOE_FIELDS = r"(?: +Length = \d+ +BitCount = \d+ +ID = \w+)?"
FRAME = TIME + r" +(?P<ch>\d+) +(?P<id>\w+?)(?P<ext>x?) +(?:Rx|Tx)"
DATA_FRAME = re.compile(FRAME + r" +d +(?P<dlc>[0-9a-fA-F])(?P<data>(?: +\w{1,3})*)" + CANOE_FIELDS)
REMOTE_FRAME = re.compile(FRAME + r" +r(?: +[0-9a-fA-F])?")
HEX_ID, DEC_ID = re.compile(r"[0-9A-Fa-f]{1,8}"), re.compile(r"\d{1,9}")
HEX_BYTE, DEC_BYTE = re.compile(r"[0-9A-Fa-f]{2}"), re.compile(r"\d{1,3}")


class AscError(ValueError):
    pass


def parse_date(text: str) -> datetime:
    m = DATE.fullmatch(text.strip())
    if m is None:
        raise AscError(f"not a date: {text!r}")
    clock = m["time"] + (" " + m["ampm"].upper() if m["ampm"] else "")
    fmt = "%a %b %d %I:%M:%S %p %Y" if m["ampm"] else "%a %b %d %H:%M:%S %Y"
    try:
        when = datetime.strptime(f"{m['wd']} {m['mon']} {m['day']} {clock} {m['year']}", fmt)
    except ValueError as e:
        raise AscError(f"not a date: {text!r} ({e})") from None
    return when.replace(microsecond=int((m["ms"] or "0").ljust(3, "0")) * 1000)


def read_asc(path: Path) -> list[Frame]:
    lines = [(n, line.strip()) for n, line in enumerate(path.read_text().splitlines(), 1)]
    lines = [(n, line) for n, line in lines if line and not line.startswith("//")]

    def fail(n: int, why: str) -> AscError:
        return AscError(f"{path.name}:{n}: {why}")

    it = iter(lines)
    n, line = next(it, (0, ""))
    if not line.startswith("date "):
        raise fail(n, f"expected the 'date' header, got {line!r}")
    parse_date(line[5:])
    n, line = next(it, (n, ""))
    m = BASE.fullmatch(line)
    if m is None:
        raise fail(n, f"expected 'base hex|dec  timestamps absolute|relative', got {line!r}")
    radix, relative = (16 if m["base"] == "hex" else 10), m["ts"] == "relative"
    n, line = next(it, (n, ""))
    if line in ("internal events logged", "no internal events logged"):
        n, line = next(it, (n, ""))
    if not line.lower().startswith("begin triggerblock"):
        raise fail(n, f"expected 'Begin Triggerblock <date>', got {line!r}")
    parse_date(line[len("begin triggerblock") :])
    frames: list[Frame] = []
    t = 0.0
    for n, line in it:
        if line.lower() == "end triggerblock":
            extra = next(it, None)
            if extra is not None:
                raise fail(extra[0], f"a line after 'End TriggerBlock': {extra[1]!r}")
            return frames
        stamp, frame = _event(line, radix, lambda why, n=n: fail(n, why))
        t = t + stamp if relative else stamp
        if frame is not None:
            frames.append((t, *frame))
    raise fail(n, "no 'End TriggerBlock': the file is cut off")


def _event(line: str, radix: int, fail) -> tuple[float, tuple[int, bytes, int] | None]:
    if m := START.fullmatch(line):
        return float(m["t"]), None
    byte = HEX_BYTE if radix == 16 else DEC_BYTE
    if m := DATA_FRAME.fullmatch(line):
        dlc, tokens = int(m["dlc"], 16), m["data"].split()
        if dlc > 8:
            raise fail(f"DLC {dlc} on a classic CAN frame")
        if len(tokens) != dlc:
            raise fail(f"DLC {dlc} but {len(tokens)} data bytes")
        if not all(byte.fullmatch(b) and int(b, radix) < 256 for b in tokens):
            raise fail(f"data bytes {m['data'].strip()!r} are not bytes in base {radix}")
        data = bytes(int(b, radix) for b in tokens)
    elif m := REMOTE_FRAME.fullmatch(line):
        data = b""
    else:
        raise fail(f"not an event of a classic CAN log: {line!r}")
    if not (HEX_ID if radix == 16 else DEC_ID).fullmatch(m["id"]):
        raise fail(f"id {m['id']!r} is not a number in base {radix}")
    can_id = int(m["id"], radix)
    if can_id >= (1 << 29 if m["ext"] else 1 << 11):
        raise fail(f"id {m['id']} out of range for a {'29' if m['ext'] else '11'}-bit id")
    channel = int(m["ch"])
    if channel < 1:
        raise fail(f"channel {channel}: channels count from 1")
    return float(m["t"]), (can_id, data, channel - 1)
