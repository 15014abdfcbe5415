"""What every benchmark shares: its command line (a dataclass through tyro), the command that
wrote a section, the machine it ran on in one line, and its own section of docs/benchmarks.md
(kippo.run.sections: replaced between its markers, so each benchmark rewrites only what it
measured)."""

from __future__ import annotations

import dataclasses
import os
import platform
import shlex
from typing import Optional, TypeVar

import tyro

from kippo.run.sections import read_section, write_section  # noqa: F401 - the benchmarks' sections

C = TypeVar("C")


def parse(config: type[C], argv: Optional[list[str]], name: str) -> C:
    """Every benchmark's command line: its dataclass through tyro (`python -m benchmarks NAME
    --help`); `kippo bench` is the training benchmark's."""
    prog = "kippo bench" if name == "training" else f"python -m benchmarks {name}"
    return tyro.cli(config, args=argv, prog=prog)


def command(name: str, cfg) -> str:
    """The command that wrote a section, rebuilt from its config (options that differ from the
    defaults), for the section's "Written by" line."""
    words = ["kippo bench"] if name == "training" else ["python -m benchmarks", name]
    for f in dataclasses.fields(cfg):
        v, default = getattr(cfg, f.name), f.default
        if f.default is dataclasses.MISSING and f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        if v == default or f.name == "child":
            continue
        flag = "--" + f.name.replace("_", "-")
        if isinstance(v, bool):
            words.append(flag if v else "--no-" + f.name.replace("_", "-"))
        elif isinstance(v, (tuple, list)):
            positional = "Positional" in str(f.type)
            words += ([] if positional else [flag]) + [shlex.quote(str(x)) for x in v]
        elif "Positional" in str(f.type):
            words.append(shlex.quote(str(v)))
        else:
            words += [flag, shlex.quote(str(v))]
    return " ".join(words)


# AMD's CPU families and models -> the core's name: the machines kippo is measured on say only
# "AMD EPYC", and the cores differ 2x in GEMM rate (Zen 1 executes AVX2 as two 128-bit halves)
AMD_CORES = ((23, 0x00, 0x2F, "Zen 1"), (23, 0x30, 0xFF, "Zen 2"), (25, 0x00, 0x0F, "Zen 3"),
             (25, 0x10, 0x1F, "Zen 4"), (25, 0x20, 0x5F, "Zen 3"), (25, 0x60, 0xFF, "Zen 4"), (26, 0x00, 0xFF, "Zen 5"))


def cpu_name(cpuinfo: str) -> str:
    """The CPU of /proc/cpuinfo's text: its model name, and for AMD its family, model and core."""
    field = lambda key: next((line.split(":", 1)[1].strip() for line in cpuinfo.splitlines()
                              if line.split(":", 1)[0].strip() == key), "")
    name, vendor = field("model name"), field("vendor_id")
    if vendor != "AuthenticAMD" or not field("cpu family").isdigit() or not field("model").isdigit():
        return name
    fam, model = int(field("cpu family")), int(field("model"))
    core = next((c for f, lo, hi, c in AMD_CORES if f == fam and lo <= model <= hi), "")
    return f"{name} (family {fam} model {model}{': ' + core if core else ''})"


def machine() -> str:
    import torch  # late: the report helpers are used without torch (docs/results/make_summary.py)
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            cpu = cpu_name(f.read()) or cpu
    except OSError:
        pass
    return (f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, torch {torch.__version__} "
            f"({torch.backends.cpu.get_cpu_capability()}), torch threads {torch.get_num_threads()} default / 1 used")
