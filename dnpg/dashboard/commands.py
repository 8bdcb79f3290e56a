"""``dnpg dashboard RUN_DIR`` and ``dnpg export tensorboard RUN_DIR`` (aiohttp is imported only when serving)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def register(app: typer.Typer) -> None:
    @app.command()
    def dashboard(run_dir: Path = typer.Argument(..., help="run directory (live or finished)"),
                  port: int = typer.Option(8765, "--port", help="TCP port (0: a free one)"),
                  host: str = typer.Option("127.0.0.1", "--host", help="address to listen on"),
                  interval: float = typer.Option(0.5, "--interval", min=0.05, help="seconds between reads of the run"),
                  watch_pid: Optional[int] = typer.Option(None, "--watch-pid", hidden=True,
                                                          help="stop when this process is gone (dnpg run --dashboard)")):
        """A live web page of a run: graph, learning curves, faults, and kill / restart / isolate / heal / stop."""
        from dnpg.errors import UserError
        if not 0 <= port <= 65535:
            raise UserError(f"--port {port}: not a TCP port")
        from dnpg.dashboard.server import serve
        serve(run_dir, host, port, interval=interval, watch_pid=watch_pid)

    export = typer.Typer(help="write a run's metrics in another format", no_args_is_help=True)
    app.add_typer(export, name="export")

    @export.command()
    def tensorboard(run_dir: Path = typer.Argument(..., help="run directory"),
                    out: Optional[Path] = typer.Option(None, "--out", help="directory (default RUN_DIR/tensorboard)")):
        """TensorBoard event files of metrics.jsonl (view: tensorboard --logdir DIR)."""
        from dnpg.dashboard.tfevents import export as export_tb
        typer.echo(f"wrote {export_tb(run_dir, out)}")
