"""The ``dnpg`` command line. Bad input: one line on stderr, exit code 2, no traceback."""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import List, Optional

import typer

from dnpg.errors import UserError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Distributed Neural Policy Gradient: serial reference, baseline and the multi-process runtime.")

SetOpt = typer.Option(None, "--set", help="override a scenario value: section.key=value (repeatable)")


def _problem(scenario: Path, overrides: list[str] | None):
    from dnpg.envs.probe import resolve
    from dnpg.model.config import load_scenario
    from dnpg.model.problem import Problem
    p = Problem(resolve(load_scenario(scenario, overrides or []), in_process=True))  # a PettingZoo env: probed here
    _ = p.d, p.schedule  # validate features and topology now: errors are one line
    return p


def _done(out: Path, summary: dict) -> None:
    g = summary.get("gap")
    typer.echo(f"{summary['mode']} {summary['scenario']}: {summary['rounds']} rounds in {summary['wall_s']:.1f} s, "
               f"J {summary['J_initial']:.6f} -> {summary['J_final']:.6f}"
               + (f" +- {summary['J_final_half_width']:.6f} (Monte Carlo, 95%)" if summary.get("J_final_half_width") else "")
               + (f" (J* {summary['J_star']:.6f}, gap {100 * g:.2f}%)" if g is not None else ""))
    typer.echo(f"results: {out}/summary.json, {out}/metrics.jsonl")


@app.command()
def sim(scenario: Optional[Path] = typer.Argument(None, help="scenario TOML (with --replay: optional, must be the run's)"),
        out: Optional[Path] = typer.Option(None, "--out", help="run directory to write (--replay: default RUN_DIR/replay)"),
        set_: Optional[List[str]] = SetOpt, quiet: bool = typer.Option(False, "--quiet", help="no progress bar"),
        # message log (dnpg.msglog.recorder): RUN_DIR/messages.mcap from the in-memory bus
        record: str = typer.Option("off", "--record", help="message log RUN_DIR/messages.mcap: sample | all | off"),
        record_every: int = typer.Option(10, "--record-every", help="with --record sample: full vectors every R-th round"),
        replay: Optional[Path] = typer.Option(None, "--replay", help="a finished run's directory: run its scenario "
                                              "with the decisions timing made in it and compare the bits (exit 1: "
                                              "they differ; the first difference is printed)"),
        as_json: bool = typer.Option(False, "--json", help="with --replay: print the comparison as JSON")):
    """Run Algorithm 1 in one process: the agents', envserver's and coordinator's cores on an in-memory bus."""
    from dnpg.msglog.recorder import check_record_options
    if replay is not None:
        from dnpg.run.replay import replay_run, verdict
        if record != "off":
            raise UserError("--record: a replay writes no message log (it compares with the run's)")
        report = replay_run(replay, out, scenario, set_, progress=not quiet and not as_json)
        typer.echo(json.dumps(report, indent=1) if as_json else "\n".join(verdict(report)))
        raise typer.Exit(0 if report["equal"] else 1)
    if scenario is None or out is None:
        raise UserError("dnpg sim needs a SCENARIO and --out DIR (or --replay RUN_DIR)")
    check_record_options(record, record_every)
    problem = _problem(scenario, set_)  # bad input is one line before the cores (and numba) are loaded
    from dnpg.run.serial import run_serial
    _done(out, run_serial(problem, out, progress=not quiet, record=record, record_every=record_every))


@app.command()
def baseline(scenario: Path, out: Path = typer.Option(..., "--out", help="run directory to write"),
             set_: Optional[List[str]] = SetOpt, quiet: bool = typer.Option(False, "--quiet")):
    """Run the centralized exact tabular softmax policy gradient (Mei et al. 2020)."""
    problem = _problem(scenario, set_)  # first: bad input is answered before torch and the kernels load
    from dnpg.experiments.centralized import run_baseline
    _done(out, run_baseline(problem, out, progress=not quiet))


@app.command()
def optimum(scenario: Path, as_json: bool = typer.Option(False, "--json", help="print JSON"),
            set_: Optional[List[str]] = SetOpt):
    """States, J of the uniform policy and the optimum J* (exact evaluator and value iteration)."""
    problem = _problem(scenario, set_)  # first: bad input is answered before the kernels load
    from dnpg.model.exact import optimal_J, uniform_J
    w = problem.world
    if problem.scenario.env.kind != "path":
        raise UserError(f"{scenario}: not a path network: no exact optimum (J is a Monte Carlo estimate)")
    if not w.enumerable:
        raise UserError(f"{scenario}: {w.n_states} joint states are too many to enumerate; no exact optimum")
    res = {"states": w.n_states, "J_uniform": uniform_J(w), "J_star": optimal_J(w)}
    if as_json:
        typer.echo(json.dumps(res))
    else:
        typer.echo(f"states {res['states']}  J_uniform {res['J_uniform']:.12f}  J_star {res['J_star']:.12f}")


def _register_runtime() -> None:
    try:
        from dnpg.run import launcher
    except ImportError:  # the distributed runtime is optional at import time of this module
        return
    launcher.register(app)
    from dnpg.run import control, zygote  # live control: kill, restart, isolate, heal, status
    control.register(app)
    zygote.set_command(run_command)  # the children dnpg run forks run their command through it


def _register_extras() -> None:  # dnpg plot, dnpg experiment (matplotlib is imported only when drawing)
    from dnpg.experiments import plot, runner as experiment
    plot.register(app)
    experiment.register(app)


_registered = False


def _register() -> None:
    global _registered
    if _registered:
        return
    _registered = True
    _register_runtime()
    _register_extras()
    from dnpg.experiments.scenario_gen import register as register_scenario  # dnpg scenario layered
    register_scenario(app)
    from dnpg.dashboard.commands import register as register_dashboard  # dnpg dashboard, dnpg export tensorboard
    register_dashboard(app)


def run_command(args: list[str] | None = None) -> int:
    """Run one dnpg command (``args``; default sys.argv[1:]) and return its exit code. Bad input is one line on stderr
    and exit 2, never a traceback. ``dnpg run`` calls it in the children it forks (dnpg.run.zygote)."""
    _register()
    try:
        rc = app(args=args, standalone_mode=False)  # click returns a command's typer.Exit code without standalone
    except UserError as e:
        typer.echo(f"error: {e}", err=True)
        return e.exit_code
    except (typer.Exit, SystemExit) as e:
        code = getattr(e, "exit_code", getattr(e, "code", 0))
        return code or 0
    except typer.Abort:
        typer.echo("aborted", err=True)
        return 130
    except Exception as e:  # click usage errors (typer vendors click): one line, exit 2
        if hasattr(e, "format_message") and hasattr(e, "exit_code"):
            ctx = getattr(e, "ctx", None)
            where = f" (see '{ctx.command_path} --help')" if ctx is not None else ""
            typer.echo(f"error: {e.format_message()}{where}", err=True)
            return 2
        raise
    return rc if isinstance(rc, int) else 0


def main() -> None:
    from dnpg.threads import limit_env
    limit_env()  # one OpenMP/BLAS thread, before numpy/torch load; children inherit it
    sys.exit(run_command())


if __name__ == "__main__":
    main()
