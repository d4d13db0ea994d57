"""liblsl's configuration file (lsl_api.cfg), found through the LSLAPICFG variable.

liblsl reads its configuration once per process, at its first use: LSLAPICFG must be set
before then (before `phrilab serve --lsl` starts, or before a test's first pylsl call). A lab
uses liblsl's defaults or its own file (docs/lsl.md); tests and benchmarks use MACHINE_ONLY,
which keeps discovery on this machine: no multicast or broadcast leaves it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Final

ENV: Final = "LSLAPICFG"

MACHINE_ONLY: Final = """\
; phrilab: LSL on this machine only (tests, benchmarks, a LabRecorder on the station PC).
[ports]
IPv6 = disable

[multicast]
ResolveScope = machine
Interfaces = {127.0.0.1}

[lab]
KnownPeers = {127.0.0.1}

[log]
level = -1
"""
"""Discovery by unicast to 127.0.0.1 only (ResolveScope = machine sends to MachineAddresses,
127.0.0.1 by default, with TTL 0); IPv6 off; liblsl logs warnings and errors only."""


def write_machine_only(directory: Path) -> Path:
    """MACHINE_ONLY written to DIRECTORY/lsl_api.cfg; its path."""
    path = Path(directory) / "lsl_api.cfg"
    path.write_text(MACHINE_ONLY)
    return path


def use_machine_only(directory: Path) -> Path:
    """Write MACHINE_ONLY and point LSLAPICFG at it (this process and its children): call it
    before the process's first pylsl call. Its path."""
    path = write_machine_only(directory)
    os.environ[ENV] = str(path)
    return path
