"""``maqp reproduce``: regenerate the paper's Tables 1–5 (per-run JSON results + Markdown/JSON tables)."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Optional

import typer

from maqp.cli import defaults as D
from maqp.cli._common import MaqpError, fail


def register(app: typer.Typer) -> None:
    @app.command("reproduce")
    def reproduce(
        budget: str = typer.Option("smoke", "--budget", "-b",
                                   help="smoke (minutes, CI) | cpu (hours on 2 cores) | paper (50 × 1000 steps, GPU)."),
        tables: str = typer.Option("1,2,3,4,5", "--tables", "-t", help="Comma-separated paper tables (1-5)."),
        weights: Optional[list[str]] = typer.Option(
            None, "--weights", "-w", metavar="NAME=PATH",
            help="NAME=PATH weights of a paper row (ggcnn, ggcnn2, grconvnet, fcgnet, seresunet); repeatable. "
                 "PATH may be zoo:NAME."),
        weights_dir: Optional[Path] = typer.Option(
            None, "--weights-dir",
            help="Folder of real checkpoints (e.g. ../shared/weights): grconvnet3_cornell_rgbd_ch16, "
                 "ggcnn2tc_cornell_rgbd, ggcnn_cornell_depth are used for their rows."),
        networks: Optional[str] = typer.Option(None, "--networks", "-n",
                                               help="Comma-separated rows to run (default: every row with weights)."),
        dataset: str = typer.Option("cornell", "--dataset", "-d", help="Dataset of Tables 1, 3, 4, 5."),
        root: Optional[Path] = typer.Option(None, "--root", "-r",
                                            help="Its folder (smoke without --root: synthetic stand-in)."),
        ocid_root: Optional[Path] = typer.Option(None, "--ocid-root", help="OCID_grasp folder for Table 2."),
        out: Optional[Path] = typer.Option(None, "--out", "-o",
                                           help="Results folder (default runs/reproduce; with --from-results: "
                                                "that folder)."),
        work: Optional[Path] = typer.Option(None, "--work",
                                            help="Folder for trained patches, evaluation caches and created networks "
                                                 "(default: --out)."),
        device: str = typer.Option("cpu", "--device", help="cpu | cuda[:N]."),
        resume: bool = typer.Option(False, "--resume", help="Continue a run in --out (finished jobs are kept)."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace a run in --out."),
        train_missing: bool = typer.Option(False, "--train-missing",
                                           help="Train rows without weights first with maqp train (budget schedule)."),
        zoo: bool = typer.Option(True, "--zoo/--no-zoo", help="Use bundled zoo models for rows without weights."),
        seed: int = typer.Option(0, "--seed", min=0, help="Seed of patch init/batches and of the placements."),
        threads: int = typer.Option(D.THREADS, "--threads", min=0, help=D.THREADS_HELP),
        executor: str = typer.Option("serial", "--executor",
                                     help="serial (one process) | ray (the independent jobs in parallel on a Ray "
                                          "cluster; pip install 'maqp[ray]'). The records are the same."),
        address: Optional[str] = typer.Option(None, "--address",
                                              help="Ray cluster to join (HOST:PORT or 'auto'; default: start a "
                                                   "local one with every CPU)."),
        from_results: Optional[Path] = typer.Option(
            None, "--from-results",
            help="Only rebuild tables.md/tables.json from the run JSONs in this folder (no computation)."),
    ) -> None:
        """Regenerate the paper's Tables 1-5 (ours, paper, delta) for the networks and datasets available.

        Each (table, network, variant) writes OUT/runs/table<T>/<network>__<variant>.json; the tables
        (OUT/tables.md, OUT/tables.json) are rendered from those files only.
        """
        try:
            from maqp.experiments.reproduce import ReproduceConfig, rebuild_tables, run_reproduce

            if from_results is not None:
                doc = rebuild_tables(from_results, out)
                typer.echo(f"rebuilt {len(doc['tables'])} table(s) from {doc['n_runs']} run file(s): "
                           f"{Path(out or from_results) / 'tables.md'}")
                return
            out = out or Path("runs/reproduce")
            if not threads:
                D.apply_threads(0)  # the free cores now (a given --threads is set by the run itself)
            argv = shlex.join(["maqp", *sys.argv[1:]]) if Path(sys.argv[0]).name == "maqp" else None
            cfg = ReproduceConfig(
                budget=budget, tables=tables, weights=list(weights or []),  # type: ignore[arg-type]
                weights_dir=str(weights_dir) if weights_dir else None, networks=networks,  # type: ignore[arg-type]
                dataset=dataset, root=str(root) if root else None, ocid_root=str(ocid_root) if ocid_root else None,
                out=str(out), work=str(work) if work else None, device=device, resume=resume, overwrite=overwrite, train_missing=train_missing,
                use_zoo=zoo, seed=seed, threads=threads, command=argv, executor=executor, address=address,
            )
            doc = run_reproduce(cfg, log=lambda s: typer.echo(s, err=True))
        except MaqpError as e:
            fail(str(e))
        typer.echo(f"{doc['n_ok']} of {doc['n_runs']} job(s) finished; tables: {Path(out) / 'tables.md'}")
