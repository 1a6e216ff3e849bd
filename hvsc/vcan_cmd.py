"""`hvsc vcan`: run a command inside the QEMU VM where vcan0 is up (hvsc.vm)."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    v = sub.add_parser(
        "vcan",
        help="run a command inside a small Linux VM where vcan0 is up",
        description="Boot a QEMU (TCG) virtual machine that mounts this machine's root "
        "read-only, brings up vcan0, runs COMMAND in the current directory and returns its "
        "exit status and output. Installs what it needs on first use (root).",
    )
    v.add_argument("command", nargs=argparse.REMAINDER, help="-- COMMAND [ARGS...]")
    v.add_argument("--memory", default="1024M")
    v.add_argument("--timeout", type=float, default=1800.0, help="seconds before the VM is killed")
    v.set_defaults(func=run_vcan)


def run_vcan(args: argparse.Namespace) -> int:
    from hvsc.outputs import print_error
    from hvsc.vm.run import VmError, run_in_vm

    cmd = list(args.command)
    if cmd and cmd[0] == "--":
        cmd = cmd[1:]
    if not cmd:
        print_error(args.prog, "give a command after --, e.g. hvsc vcan -- ip link")
        return 2
    try:
        return run_in_vm(cmd, memory=args.memory, timeout_s=args.timeout)
    except VmError as exc:
        print_error(args.prog, str(exc))
        return 3  # the VM failed, not the command (whose own status is returned)
