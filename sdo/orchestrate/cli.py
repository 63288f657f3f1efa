"""``sdo-run``: run, dry-run, sync or show the status of a study.

    sdo-run SPEC [--dry-run] [--json] [--store DIR] [--executor inprocess|ray] [--ray-address ADDR]
                 [--tracking-uri URI] [--no-mlflow] [--set k=v ...] [--only STAGE]
                 [--stages-module MOD ...] [--retry-failed] [--report-dir DIR] [--no-report]
                 [--wait] [--no-redo] [--reuse-lock]
    sdo-run sync SPEC [--store DIR] [--tracking-uri URI] [--set k=v ...] [--wait]
    sdo-run status SPEC [--store DIR] [--json] [--set k=v ...]
    sdo-run verify SPEC [--store DIR] [--set k=v ...]

When the runs are over (not on --dry-run, a refusal or Ctrl-C) the study report is built into
reports/<study>/ (--report-dir DIR, --no-report; a user's output, git-ignored); a report error is
printed and does not change the exit code. The last lines printed are the headline: what each stage
finished, the paired result, the policies against a zero-torque policy, and a warning where the
budget cannot show the paper's effect. A flag that only applies with another one is refused without it.

Exit codes: 0 done, 1 some run failed (verify: some check failed), 2 refused input or environment
(one line on stderr, nothing written), 130 interrupted by Ctrl-C, 143 by SIGTERM (both resumable:
run the same command again).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys

from .executors import ExecutorError
from .plan import make_plan
from .progress import print_plan
from .registry import RegistryError
from .runner import (EXIT_FAILED, EXIT_TERMINATED, EXIT_USAGE, EngineError, check_plan, run_study, sync_study,
                     verify_study)
from .spec import SpecError, load_study
from .store import RunStore, StoreError

COMMANDS = ("sync", "status", "verify")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("spec", help="a study spec (YAML)")
    p.add_argument("--store", default="runs", help="run store directory (default ./runs)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="PATH=VALUE",
                   help="override a spec field before validation, e.g. stages[2].ppo.num_envs=64 or formal.seeds=[0,1]")
    p.add_argument("--only", default=None, metavar="STAGE", help="only this stage and what it needs")


SUBCOMMANDS = {
    "run": "(the default: `sdo-run SPEC`) run whatever the study still needs, then report and print the headline",
    "sync": "re-sync the run store into MLflow (after --no-mlflow, a server outage, or runs made elsewhere)",
    "status": "show every run's key, stage, condition, seed and status (done / partial / todo / waiting)",
    "verify": "check every stored run of the spec (checksums of its files and artifacts) and list what is wrong",
}
DESCRIPTIONS = {
    "run": "Run a study spec: every stage's runs that are not done yet (resumable), then the report and "
           "a headline of what it found.",
    "sync": SUBCOMMANDS["sync"].capitalize() + ".",
    "status": SUBCOMMANDS["status"].capitalize() + ".",
    "verify": SUBCOMMANDS["verify"].capitalize() + ".",
}
EPILOG = ("subcommands:\n" + "\n".join(f"  {k:<7} {v}" for k, v in SUBCOMMANDS.items()) +
          "\n\n`sdo-run sync --help`, `sdo-run status --help`, `sdo-run verify --help`: their options.\n"
          "exit codes: 0 done, 1 some run failed (verify: some check failed), 2 refused input (one line on "
          "stderr, nothing written), 130 interrupted, 143 terminated (run the same command again to resume).")


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, no usage block
        self.exit(EXIT_USAGE, f"{self.prog}: {message}\n")


def _parser(cmd: str) -> argparse.ArgumentParser:
    p = _Parser(prog=f"sdo-run{'' if cmd == 'run' else ' ' + cmd}", description=DESCRIPTIONS[cmd],
                epilog=EPILOG if cmd == "run" else None, formatter_class=argparse.RawDescriptionHelpFormatter)
    _common(p)
    if cmd in ("run", "status"):
        p.add_argument("--json", action="store_true",
                       help="print the plan as JSON" + (" (with --dry-run)" if cmd == "run" else ""))
    if cmd == "run":
        p.add_argument("--dry-run", action="store_true", help="print the plan and exit")
        p.add_argument("--executor", choices=["auto", "inprocess", "ray"], default="auto",
                       help="default: ray where it is installed, else inprocess")
        p.add_argument("--ray-address", default=None, help="connect to a Ray cluster (default: start a local one)")
        p.add_argument("--stages-module", action="append", default=[], metavar="MOD",
                       help="extra module (dotted name or .py path) registering stage functions")
        p.add_argument("--retry-failed", action="store_true", help="run failed runs again")
        p.add_argument("--report-dir", default=None, metavar="DIR",
                       help="where the study report goes when the runs are over (default reports/<study>/)")
        p.add_argument("--no-report", action="store_true",
                       help="do not build the study report at the end (also: environment SDO_NO_REPORT=1)")
    if cmd in ("run", "sync"):
        p.add_argument("--tracking-uri", default=None,
                       help="MLflow tracking URI (default sqlite:///mlflow.db, the UI: `mlflow ui --backend-store-uri URI`)")
    if cmd in ("run", "sync"):
        p.add_argument("--wait", action="store_true",
                       help="wait while another sdo-run uses the store (default: refuse at once)")
    if cmd == "run":
        p.add_argument("--no-redo", action="store_true",
                       help="refuse (naming the file) instead of redoing a run whose stored files fail their checks")
        p.add_argument("--reuse-lock", action="store_true",
                       help="keep a validation lock file chosen from other runs than the spec sweeps now")
        p.add_argument("--no-mlflow", action="store_true", help="do not log to MLflow")
        p.add_argument("--sync-every", type=float, default=None, metavar="S",
                       help="seconds between MLflow metric syncs of running runs (default 10)")
    return p


def _refuse(msg: str) -> int:
    sys.stderr.write(msg.rstrip().replace("\n", " ") + "\n")
    return EXIT_USAGE


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    cmd = argv[0] if argv and argv[0] in COMMANDS else "run"
    if cmd != "run":
        argv = argv[1:]
    parser = _parser(cmd)
    args = parser.parse_args(argv)
    if cmd == "run":
        refuse = [(args.json and not args.dry_run, "--json needs --dry-run (it prints the plan as JSON)"),
                  (args.report_dir is not None and args.no_report, "--report-dir contradicts --no-report"),
                  (args.tracking_uri is not None and args.no_mlflow, "--tracking-uri contradicts --no-mlflow"),
                  (args.sync_every is not None and args.no_mlflow, "--sync-every contradicts --no-mlflow"),
                  (args.ray_address is not None and args.executor == "inprocess",
                   "--ray-address needs --executor ray (or auto)")]
        for bad, msg in refuse:
            if bad:
                parser.error(msg)
        if args.sync_every is None:
            args.sync_every = 10.0
    if getattr(args, "tracking_uri", None) is None and cmd in ("run", "sync"):
        args.tracking_uri = "sqlite:///mlflow.db"
    terminated = []
    if cmd != "run" or args.dry_run:  # SIGTERM outside a run: exit 143 in one line, no traceback
        def on_term(signum, frame):
            terminated.append(signum)
            raise KeyboardInterrupt

        signal.signal(signal.SIGTERM, on_term)
    try:
        if cmd == "verify":
            n = verify_study(args.spec, overrides=args.overrides, store=args.store, only=args.only)
            return EXIT_FAILED if n else 0
        if cmd == "sync":
            n = sync_study(args.spec, overrides=args.overrides, store=args.store, tracking_uri=args.tracking_uri,
                           only=args.only, wait=args.wait)
            print(f"synced {n} runs into {args.tracking_uri}")
            return 0
        if cmd == "status" or args.dry_run:
            study = load_study(args.spec, args.overrides)
            if args.only and args.only not in study.stages:
                raise SpecError(args.spec, "--only", f"unknown stage '{args.only}'")
            plan = make_plan(study, RunStore(args.store), only=args.only)
            if cmd == "run":  # a dry run refuses what the run would refuse
                check_plan(plan, redo=not args.no_redo, reuse_lock=args.reuse_lock)
            if args.json:
                json.dump(plan.to_json(), sys.stdout, indent=1)
                sys.stdout.write("\n")
            else:
                print_plan(plan)
            return 0
        res = run_study(args.spec, overrides=args.overrides, store=args.store, executor=args.executor,
                        ray_address=args.ray_address, tracking_uri=None if args.no_mlflow else args.tracking_uri,
                        only=args.only, stages_modules=args.stages_module, retry_failed=args.retry_failed,
                        handle_sigint=True, sync_every=args.sync_every,
                        report=not (args.no_report or os.environ.get("SDO_NO_REPORT", "") not in ("", "0")),
                        report_dir=args.report_dir, wait=args.wait, redo=not args.no_redo,
                        reuse_lock=args.reuse_lock)
        return res.exit_code
    except (SpecError, RegistryError, ExecutorError, EngineError, StoreError) as e:
        return _refuse(str(e))
    except ValueError as e:  # e.g. a corrupt lock file
        return _refuse(f"{args.spec}: {e}")
    except BrokenPipeError:
        return 0
    except KeyboardInterrupt:
        if terminated:
            sys.stderr.write("terminated\n")
            return EXIT_TERMINATED
        sys.stderr.write("interrupted\n")
        return 130
    except OSError as e:  # disk full, read-only, permissions: one line with the path
        where = e.filename or args.store
        return _refuse(f"{where}: {e.strerror or type(e).__name__}" + (f" ({type(e).__name__})" if e.strerror else ""))


def run_main() -> None:
    sys.exit(main())


if __name__ == "__main__":
    run_main()
