"""Command-line checks shared by `facefind` and every service: a bad argument is one line, exit status 2.

    p = cliargs.ArgumentParser(prog="python -m services.actor")
    p.add_argument("--persons", type=cliargs.persons, default="0")
    p.add_argument("--connect", type=cliargs.endpoint, action="append")
    # `... --persons 99` -> "python -m services.actor: error: argument --persons: person 99 is not in 0..23 ..."

Every check here runs while argparse parses, so nothing has opened a session, a camera or a file for
writing yet. The types return what the command used before (the text for persons and --set, a Path for
files), so a parser only changes its `type=`. `guarded_main` wraps a main(): a Zenoh session that cannot
open is one line (exit 1), any other exception is a bug and says so under its traceback (exit 1).
"""

from __future__ import annotations

import argparse
import math
import re
import sys
import traceback
from collections.abc import Callable
from pathlib import Path

N_PERSONS = 91  # facefind_common.sim.persons.N_PERSONS (not imported: it loads OpenCV; a test keeps them equal)
N_VARIANTS = 2  # capture variants: 0 the training images, 1 the test images (sim/rigs.py _check_variant)
MCAP_MAGIC = b"\x89MCAP0\r\n"


class ArgumentParser(argparse.ArgumentParser):
    """argparse without the usage block on errors: one line `PROG: error: MESSAGE (see PROG --help)`.
    Subparsers made from it are of this class too (argparse's add_subparsers default)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def arg_type(fn: Callable) -> Callable:
    """An argparse type whose ValueError becomes argparse's message (argparse would print only 'invalid X value')."""

    def check(text: str):
        try:
            return fn(text)
        except (ValueError, OSError) as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    check.__name__ = fn.__name__
    return check


# -- numbers -------------------------------------------------------------------------------------------------
def int_at_least(low: int, high: int | None = None) -> Callable[[str], int]:
    """An int type in low..high (high None: no upper bound)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise ValueError(f"must be an integer {_range(low, high)}, got {text!r}") from None
        if value < low or (high is not None and value > high):
            raise ValueError(f"must be an integer {_range(low, high)}, got {value}")
        return value

    parse.__name__ = f"int_{low}"
    return arg_type(parse)


def _range(low, high) -> str:
    return f">= {low}" if high is None else f"in {low}..{high}"


positive_int = int_at_least(1)
nonnegative_int = int_at_least(0)
port = int_at_least(1, 65535)


def number_in(low: float = 0.0, high: float | None = None, *, open_low: bool = False,
              what: str = "a number") -> Callable[[str], float]:
    """A finite float type in [low, high] ((low, high] with open_low)."""

    def parse(text: str) -> float:
        if high is None:
            allowed = f"{'>' if open_low else '>='} {low:g}"
        else:
            allowed = f"in {'(' if open_low else '['}{low:g}, {high:g}]"
        try:
            value = float(text)
        except ValueError:
            raise ValueError(f"must be {what} {allowed}, got {text!r}") from None
        if (not math.isfinite(value) or value < low or (open_low and value == low)
                or (high is not None and value > high)):
            raise ValueError(f"must be {what} {allowed}, got {text!r}")
        return value

    return arg_type(parse)


positive_seconds = number_in(0.0, open_low=True, what="a number of seconds")
fraction = number_in(0.0, 1.0, what="a success rate")


# -- persons -------------------------------------------------------------------------------------------------
def parse_person_ids(text: str, n: int = N_PERSONS, what: str = "person") -> tuple[int, ...]:
    """'0-4,7' -> (0, 1, 2, 3, 4, 7), every id in 0..n-1; ValueError names what is wrong."""
    out: list[int] = []
    hint = f"write ids in 0..{n - 1} like 0-9,12" if n > 2 else f"write {what}s in 0..{n - 1} like 0,1"
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        a, dash, b = part.partition("-")
        try:
            lo, hi = int(a), int(b) if dash else int(a)
        except ValueError:
            raise ValueError(f"{part!r} is not a {what} id or a range ({hint})") from None
        if hi < lo:
            raise ValueError(f"range {part!r} runs backwards ({hint})")
        for i in (lo, hi):
            if not 0 <= i < n:
                raise ValueError(f"{what} {i} does not exist ({hint})")
        out.extend(range(lo, hi + 1))
    if not out:
        raise ValueError(f"no {what}s in {text!r} ({hint})")
    return tuple(dict.fromkeys(out))


@arg_type
def persons(text: str) -> str:
    """--persons type: checks the ids, returns the text (commands pass it on as they did)."""
    parse_person_ids(text)
    return text


@arg_type
def variants(text: str) -> str:
    """--variants type: capture variants, 0 (training images) and/or 1 (test images); returns the text."""
    parse_person_ids(text, N_VARIANTS, "variant")
    return text


# -- network -------------------------------------------------------------------------------------------------
HOST_PORT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
OTHER_PROTOCOLS = ("unixsock-stream", "unixpipe", "serial", "vsock")
_HOST = r"(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.\-]+)"


@arg_type
def endpoint(text: str) -> str:
    """A Zenoh endpoint as zenoh parses it: PROTOCOL/ADDRESS[?metadata][#config], HOST:PORT for IP links."""
    allowed = (f"write PROTOCOL/HOST:PORT, e.g. tcp/127.0.0.1:7447 (protocols {', '.join(HOST_PORT_PROTOCOLS)}; "
               f"also {', '.join(OTHER_PROTOCOLS)})")
    proto, sep, rest = text.partition("/")
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    if not sep or not address:
        raise ValueError(f"{text!r} is not a Zenoh endpoint: {allowed}")
    if proto in OTHER_PROTOCOLS:
        return text
    if proto not in HOST_PORT_PROTOCOLS:
        raise ValueError(f"{text!r}: unknown protocol {proto!r}: {allowed}")
    m = re.fullmatch(_HOST + r":(\d{1,5})", address)
    if m is None or int(m.group(2)) > 65535:
        raise ValueError(f"{text!r}: {proto} needs HOST:PORT with a port in 0..65535: {allowed}")
    return text


def epsilon_arg(text: str) -> str:
    """argparse type of every --epsilon (actors, the bridge, `facefind up`): linear, apex or a number in [0, 1]."""
    if text in ("apex", "linear"):
        return text
    try:
        if 0.0 <= float(text) <= 1.0:
            return text
    except ValueError:
        pass
    raise argparse.ArgumentTypeError(f"must be apex, linear or a number in [0, 1], got {text!r}")


# -- files -----------------------------------------------------------------------------------------------------
def check_mcap(path: Path) -> None:
    """ValueError unless `path` is a readable MCAP file that starts with a valid header record. A file cut
    later (a killed recorder) passes: the readers recover what it holds."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path}: no such file")
    if not path.is_file():
        raise ValueError(f"{path}: not a file")
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
        if head != MCAP_MAGIC:
            if MCAP_MAGIC.startswith(head):
                raise ValueError(f"{path}: truncated MCAP file ({len(head)} bytes, not even its magic)")
            raise ValueError(f"{path}: not an MCAP file (it starts with {head[:8]!r}, an MCAP file with "
                             f"{MCAP_MAGIC!r})")
        f.seek(0)
        from mcap.records import Header
        from mcap.stream_reader import StreamReader

        try:
            first = next(StreamReader(f, skip_magic=False, record_size_limit=path.stat().st_size).records)
        except Exception as e:  # mcap raises many types on corrupt input
            raise ValueError(f"{path}: corrupt or truncated MCAP header ({type(e).__name__}: {e})") from None
        if not isinstance(first, Header):
            raise ValueError(f"{path}: corrupt MCAP file (its first record is a {type(first).__name__}, "
                             "not a Header)")


@arg_type
def mcap_file(text: str) -> Path:
    """An existing MCAP file (magic and header checked); a truncated recording is fine."""
    check_mcap(Path(text))
    return Path(text)


@arg_type
def recording(text: str) -> Path:
    """A recording: an MCAP file (checked as mcap_file) or a folder (its files are checked by the command).
    A path that does not exist passes too: the command says so (report, replay and inspect already do)."""
    path = Path(text)
    if path.is_file():
        check_mcap(path)
    return path


@arg_type
def existing_dir(text: str) -> Path:
    path = Path(text)
    if not path.is_dir():
        raise ValueError(f"{path}: no such folder" if not path.exists() else f"{path}: not a folder")
    return path


@arg_type
def out_dir(text: str) -> Path:
    """A folder to write into: an existing folder or a path to create, not a file."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{path} is a file, not a folder")
    return path


# -- KEY=VALUE lists (--augment, --randomise) ----------------------------------------------------------------
def key_values(text: str, flag: str, convert: dict[str, Callable[[str], object]], kind: dict[str, str]) -> dict:
    """'a=1,b=2' -> {key: convert[key](value)} for --augment and --randomise; ValueError naming the flag and
    the key (with the allowed keys, or what its value must be: kind[key], default 'a number')."""
    out: dict = {}
    for part in text.split(","):
        key, sep, value = part.strip().partition("=")
        if not sep or key not in convert:
            raise ValueError(f"{flag} expects key=value with key in {sorted(convert)}, got {part!r}")
        try:
            out[key] = convert[key](value)
        except ValueError:
            raise ValueError(f"{flag} {key} must be {kind.get(key, 'a number')}, got {value!r}") from None
    return out


# -- main() --------------------------------------------------------------------------------------------------
def guarded_main(prog: str, main: Callable[..., int | None], argv: list[str] | None = None) -> int:
    """Runs main(argv): argparse's exit 2 passes through; a Zenoh session that cannot open is one line
    (exit 1: the router is down or unreachable, not a bug); anything else prints its traceback and a line
    saying it is a bug (exit 1)."""
    try:
        return int(main(argv) or 0)
    except KeyboardInterrupt:
        return 130
    except Exception as e:
        zenoh = sys.modules.get("zenoh")
        if zenoh is not None and isinstance(e, zenoh.ZError):
            print(f"{prog}: error: Zenoh: {e}", file=sys.stderr)
            return 1
        traceback.print_exc()
        print(f"{prog}: internal error (a bug): please report it with the traceback above", file=sys.stderr)
        return 1
