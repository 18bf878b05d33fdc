"""`python -m skycell.tools.forkserver`: starts agent processes quickly for `skycell up`.

Starting an agent costs about 2 s of CPU, nearly all of it importing torch; N agents starting
at once on a small machine take N times that. The fork server imports everything once (no
Zenoh session, no torch work) and forks one child per agent: each child is an ordinary OS
process running `skycell agent ...` (the CLI's own `main`, so its flags are the same), with its
own Zenoh session opened after the fork. It lives in tools/ because it runs the CLI; the agent
process itself (agent/process.py) never imports tools/.
"""

from __future__ import annotations

import json
import os
import signal
import sys

from skycell.protocol.member import fast_exit, set_title


def _preload() -> None:
    import torch

    torch.set_num_threads(1)
    import skycell.agent.checkpoint  # noqa: F401
    import skycell.agent.methods  # noqa: F401
    import skycell.agent.process  # noqa: F401
    import skycell.agent.runtime  # noqa: F401
    import skycell.tools.cli  # noqa: F401
    import skycell.tools.swarm.processes  # noqa: F401
    from skycell.agent.methods import make_policy

    # The first policy built in a process pays about a second of torch's lazy set-up; pay
    # it here, once, instead of in every agent.
    for method in ("cmad", "maddpg"):
        make_policy(method, 0, 2, 0)


def forkserver_main() -> int:
    """Reads one JSON line per agent, ``{"argv": [...], "log": PATH}``, forks it, and answers
    with the child's pid. Exits when its stdin closes (its parent is gone)."""
    set_title("skycell forkserver")
    _preload()
    signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # children are reaped by the kernel
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for line in sys.stdin:
        req = json.loads(line)
        pid = os.fork()
        if pid == 0:
            try:
                signal.signal(signal.SIGCHLD, signal.SIG_DFL)
                signal.signal(signal.SIGINT, signal.SIG_DFL)
                fd = os.open(req["log"], os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
                os.dup2(fd, 1)
                os.dup2(fd, 2)
                null = os.open(os.devnull, os.O_RDONLY)
                os.dup2(null, 0)
                sys.stdin = open(0)  # noqa: SIM115
                from skycell.tools.cli import main

                rc = main(req["argv"])
            except SystemExit as exc:
                rc = exc.code if isinstance(exc.code, int) else 1
            except BaseException:  # noqa: BLE001 - the child must never return to the loop
                import traceback

                traceback.print_exc()
                rc = 1
            fast_exit(int(rc or 0))
        sys.stdout.write(f"{pid}\n")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(forkserver_main())
