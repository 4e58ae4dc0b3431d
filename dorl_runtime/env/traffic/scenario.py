"""A user's SUMO scenario (.sumocfg, or net + route files) made ready for libsumo.

Only the scenario's inputs and behaviour options are used: its output and report options are
dropped (a testbed build must not write tripinfos, logs or detector files into the scenario's
folder, which may be read-only). Input files are linked into a private work folder, so that
files the scenario's own additional files write (detector outputs given by relative paths)
land in that folder too.
"""

from __future__ import annotations

import gzip
import os
import subprocess
import xml.etree.ElementTree as ET
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from dorl_runtime.env.traffic.testbed import TestbedError
from dorl_runtime.env.traffic.tools import sumo_home

_DROPPED_SECTIONS = {"output", "report", "gui_only"}
_DROPPED_OPTIONS = {"end"}  # the build decides how long to simulate


@dataclass(frozen=True)
class Scenario:
    label: str  # how errors and provenance name it
    net_file: Path  # the original network file (window bounds)
    sumo_args: list[str]  # input options for libsumo.start
    files: dict = field(default_factory=dict)  # role -> original paths, for provenance
    begin: float = 0.0  # the simulation's begin time in seconds
    begin_given: bool = False  # whether the scenario states its begin (a .sumocfg's <time><begin>)


def _split_files(value: str) -> list[str]:
    return [p for p in value.replace(",", " ").split() if p]


def _check_xml(path: Path, label: str) -> None:
    """A malformed input file can crash SUMO inside this process (libsumo segfaults): parse it first."""
    opener = gzip.open if path.name.endswith(".gz") else open
    try:
        with opener(path, "rb") as fh:
            for _ in ET.iterparse(fh, events=("end",)):
                pass
    except ET.ParseError as err:
        raise TestbedError(f"{label}: {path} is not well-formed XML ({err})") from None
    except EOFError:
        raise TestbedError(f"{label}: {path} is truncated (the compressed stream ends early)") from None
    except (OSError, zlib.error) as err:
        raise TestbedError(f"{label}: cannot read {path} ({err})") from None


def _link_inputs(paths: list[Path], workdir: Path, role: str, label: str) -> list[str]:
    out = []
    for i, p in enumerate(paths):
        if not p.is_file():
            raise TestbedError(f"{label}: {role} file {p} does not exist")
        _check_xml(p, label)
        link = workdir / f"{role}{i}-{p.name}"
        os.symlink(p.resolve(), link)
        out.append(str(link))
    return out


def from_files(net: str | os.PathLike, routes: list[str], additional: list[str], workdir: Path) -> Scenario:
    net_p = Path(net)
    label = f"scenario {net_p}"
    if not net_p.is_file():
        raise TestbedError(f"{label}: network file {net_p} does not exist")
    if not routes:
        raise TestbedError(f"{label}: give at least one route file (--routes)")
    args = ["-n", _link_inputs([net_p], workdir, "net", label)[0]]
    args += ["-r", ",".join(_link_inputs([Path(r) for r in routes], workdir, "routes", label))]
    if additional:
        args += ["-a", ",".join(_link_inputs([Path(a) for a in additional], workdir, "additional", label))]
    files = {"net": str(net_p.resolve()), "routes": [str(Path(r).resolve()) for r in routes],
             "additional": [str(Path(a).resolve()) for a in additional]}
    return Scenario(label, net_p, args, files)


def from_sumocfg(cfg: str | os.PathLike, workdir: Path) -> Scenario:
    cfg_p = Path(cfg)
    label = f"scenario {cfg_p}"
    if not cfg_p.is_file():
        raise TestbedError(f"{label}: no such file")
    try:
        tree = ET.parse(cfg_p)
    except ET.ParseError as err:
        raise TestbedError(f"{label}: not valid XML ({err})") from None
    root = tree.getroot()
    if root.tag not in ("configuration", "sumoConfiguration"):
        raise TestbedError(f"{label}: root element <{root.tag}> is not a SUMO configuration")
    base = cfg_p.resolve().parent
    net_file: Path | None = None
    files: dict = {}
    for section in list(root):
        if section.tag in _DROPPED_SECTIONS:
            root.remove(section)
            continue
        for opt in list(section):
            if opt.tag in _DROPPED_OPTIONS:
                section.remove(opt)
                continue
            value = opt.get("value")
            if section.tag == "input" and value is not None and (opt.tag.endswith("-file") or opt.tag.endswith("-files")):
                paths = [p if p.is_absolute() else base / p for p in map(Path, _split_files(value))]
                links = _link_inputs(paths, workdir, opt.tag, label)
                opt.set("value", ",".join(links))
                files[opt.tag] = [str(p) for p in paths]
                if opt.tag == "net-file":
                    net_file = paths[0]
    if net_file is None:
        raise TestbedError(f"{label}: the configuration names no <net-file>")
    clean = workdir / "scenario.sumocfg"
    tree.write(clean)
    begin_el = root.find("time/begin")
    try:
        begin = _seconds(begin_el.get("value", "0")) if begin_el is not None else 0.0
    except ValueError:
        raise TestbedError(f"{label}: <begin value={begin_el.get('value')!r}> is not a time") from None
    return Scenario(label, net_file, ["-c", str(clean)], files, begin, begin_el is not None)


def _seconds(text: str) -> float:
    """SUMO times: seconds, or [[D:]H:]M:S."""
    parts = [float(p) for p in text.strip().split(":")]
    out = 0.0
    for p, unit in zip(reversed(parts), (1, 60, 3600, 86400)):
        out += p * unit
    return out


def preflight(scen: Scenario) -> None:
    """Load the scenario once with the `sumo` binary in a child process.

    SUMO reports what it rejects there without any risk to this process (some broken inputs
    crash SUMO outright, which inside libsumo would kill the build with no message).
    """
    exe = sumo_home() / "bin" / "sumo"
    cmd = [str(exe), *scen.sumo_args, "--end", f"{scen.begin + 1:g}", "--no-step-log", "--no-warnings",
           "--duration-log.disable", "--route-steps", "0"]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=Path(scen.sumo_args[1]).parent)
    if proc.returncode == 0:
        return
    errors = [ln.strip() for ln in (proc.stderr + proc.stdout).splitlines() if ln.startswith("Error")]
    detail = "; ".join(dict.fromkeys(errors))[:800]
    if proc.returncode < 0:
        detail = f"SUMO crashed (signal {-proc.returncode}) loading it" + (f": {detail}" if detail else "")
    raise TestbedError(f"{scen.label}: SUMO rejected the scenario: {detail or f'exit code {proc.returncode}'}")
