"""`phrilab train`: train the subtask classifier on a study folder or the trial database.

    phrilab train --data studies/training --out model.phm --seed 1
    phrilab train --data sqlite:///phrilab.db --out model.phm --split-by participant
    phrilab train --data studies/training --out quick.phm --epochs 5 --stride 20
    phrilab train --data studies/training --out no-fh.phm --features v,f_int   # ablation

Defaults: the paper's network and optimiser, with the documented departures (windows every 5
samples, asinh features, augmentation, early stopping; `--paper` undoes them; see
docs/classifier.md). Every hyper-parameter has a flag. The model file is written atomically
and never overwrites an existing file.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from controller.errors import InputError


def configure(parser: argparse.ArgumentParser) -> None:
    from analysis.training import TrainConfig
    from controller.sources import FEATURE_NAMES

    d = TrainConfig()
    ds = d.dataset
    parser.add_argument("--data", required=True, metavar="DIR|URL", help="study folder or DB URL")
    parser.add_argument("--out", required=True, metavar="MODEL.phm", help="new model file")
    parser.add_argument("--seed", type=int, default=d.seed, help="training seed (%(default)s)")
    parser.add_argument("--epochs", type=int, default=d.epochs, help="at most (%(default)s)")
    parser.add_argument("--batch-size", type=int, default=d.batch_size, help="(%(default)s)")
    parser.add_argument("--lr", type=float, default=d.lr, help="Adam learning rate (%(default)s)")
    parser.add_argument("--l2", type=float, default=d.l2, help="kernel L2 (%(default)s)")
    parser.add_argument("--dropout", type=float, default=d.dropout, help="(%(default)s)")
    parser.add_argument("--hidden", type=int, default=d.hidden, help="units/layer (%(default)s)")
    parser.add_argument("--layers", type=int, default=d.layers, help="hidden layers (%(default)s)")
    parser.add_argument("--window", type=int, default=ds.window, help="samples (%(default)s)")
    parser.add_argument(
        "--stride", type=int, default=ds.stride, help="a window every N samples (%(default)s)"
    )
    parser.add_argument(
        "--split-by", choices=("trial", "participant"), default=ds.split_by, help="(%(default)s)"
    )
    parser.add_argument(
        "--validation", type=float, default=ds.validation_fraction, help="fraction (%(default)s)"
    )
    parser.add_argument("--split-seed", type=int, default=ds.seed, help="(%(default)s)")
    parser.add_argument(
        "--patience", type=int, default=d.patience, help="early stop; 0: never (%(default)s)"
    )
    parser.add_argument("--threads", type=int, default=d.threads, help="torch threads")
    parser.add_argument(
        "--whole-trial", action="store_true", help="train on the retract too (default: to RETRACT)"
    )
    parser.add_argument(
        "--features",
        default=",".join(FEATURE_NAMES),
        metavar="v,f_int,f_h",
        help="the window's features, a subset (the paper's ablation; %(default)s)",
    )
    parser.add_argument(
        "--transform",
        choices=("standard", "asinh"),
        default=ds.transform,
        help="feature transform before standardising (%(default)s)",
    )
    a = d.augment
    parser.add_argument(
        "--v-gain",
        nargs=2,
        type=float,
        default=a.v_gain,
        metavar=("LO", "HI"),
        help="augmentation: log-uniform velocity gain (%(default)s; 1 1: off)",
    )
    parser.add_argument(
        "--f-gain",
        nargs=2,
        type=float,
        default=a.f_gain,
        metavar=("LO", "HI"),
        help="augmentation: log-uniform gain of both forces (%(default)s)",
    )
    parser.add_argument(
        "--flip",
        type=float,
        default=a.flip,
        help="augmentation: probability of negating an Idle/Driving window (%(default)s)",
    )
    parser.add_argument(
        "--f-offset",
        type=float,
        default=a.f_offset_n,
        metavar="N",
        help="augmentation: sd of a constant added per force sensor and window (%(default)s)",
    )
    parser.add_argument(
        "--paper",
        action="store_true",
        help="exactly the paper: stride 1, standard features, no augmentation, patience 0 "
        "(other flags still apply on top)",
    )
    parser.add_argument("--json", action="store_true", help="print a JSON summary")
    reg = parser.add_argument_group("model registry")
    reg.add_argument(
        "--register",
        action="store_true",
        help="also store the model and its metrics in the trial database",
    )
    reg.add_argument(
        "--activate",
        action="store_true",
        help="with --register: make it the active model (arming uses it)",
    )
    reg.add_argument("--name", help="registry name (default: the output file's stem)")
    reg.add_argument("--database-url", help="registry database (default: the station's)")


def register(path: Path, name: str, database_url: str | None, activate: bool) -> dict[str, object]:
    """Store a model file in the trial database's registry; returns what was stored."""
    from server.db import make_engine, make_sessionmaker
    from server.migrate import upgrade
    from server.registry import activate as activate_model
    from server.registry import register_model
    from server.settings import get_settings

    url = database_url or get_settings().database_url
    upgrade(url)
    engine = make_engine(url)
    try:
        with make_sessionmaker(engine).begin() as session:
            row = register_model(session, path.read_bytes(), name=name)
            if activate:
                activate_model(session, row.id)
            return {"id": row.id, "sha256": row.sha256, "active": activate}
    finally:
        engine.dispose()


def run(args: argparse.Namespace) -> int:
    from analysis.datasets import DatasetConfig, build_dataset, load_trials
    from analysis.training import (
        AugmentConfig,
        Progress,
        TrainConfig,
        fit,
        paper_config,
        save_model,
    )
    from controller.sources import parse_features

    out = Path(args.out)
    if out.exists():
        raise InputError(f"{out} exists: model files are never overwritten")
    if args.activate and not args.register:
        raise InputError("--activate needs --register")
    if args.paper:  # the paper's values where the user kept our defaults
        base, paper = TrainConfig(), paper_config()
        pairs: list[tuple[str, object, object]] = [
            ("stride", base.dataset.stride, paper.dataset.stride),
            ("transform", base.dataset.transform, paper.dataset.transform),
            ("v_gain", base.augment.v_gain, paper.augment.v_gain),
            ("f_gain", base.augment.f_gain, paper.augment.f_gain),
            ("flip", base.augment.flip, paper.augment.flip),
            ("f_offset", base.augment.f_offset_n, paper.augment.f_offset_n),
            ("patience", base.patience, paper.patience),
        ]
        for name, ours, theirs in pairs:
            given = getattr(args, name)
            if (tuple(given) if isinstance(given, list | tuple) else given) == ours:
                setattr(args, name, theirs)
    dataset = DatasetConfig(
        window=args.window,
        stride=args.stride,
        split_by=args.split_by,
        validation_fraction=args.validation,
        seed=args.split_seed,
        whole_trial=args.whole_trial,
        transform=args.transform,
        features=parse_features(args.features),
    )
    augment = AugmentConfig(
        v_gain=(args.v_gain[0], args.v_gain[1]),
        f_gain=(args.f_gain[0], args.f_gain[1]),
        flip=args.flip,
        f_offset_n=args.f_offset,
    )
    config = TrainConfig(
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        l2=args.l2,
        dropout=args.dropout,
        hidden=args.hidden,
        layers=args.layers,
        patience=args.patience,
        seed=args.seed,
        threads=args.threads,
        dataset=dataset,
        augment=augment,
    )
    data = build_dataset(load_trials(args.data, whole_trial=args.whole_trial), dataset)
    from tqdm import tqdm

    batches = -(-len(data.train) // config.batch_size)
    with tqdm(
        total=config.epochs * batches,
        unit="batch",
        desc="training",
        file=sys.stderr,
        disable=args.json and not sys.stderr.isatty(),
    ) as bar:
        state = {"val": float("nan"), "best": 0}

        def progress(p: Progress) -> None:
            bar.n = (p.epoch - 1) * p.batches + p.batch
            if p.val_accuracy is not None:
                state["val"], state["best"] = p.val_accuracy, p.best_epoch
            bar.set_postfix(
                epoch=p.epoch,
                loss=f"{p.loss:.4f}",
                acc=f"{p.accuracy:.4f}",
                val_acc=f"{state['val']:.4f}",
                best=state["best"],
                refresh=False,
            )
            bar.refresh()

        trained = fit(data, config, progress)
        bar.n = bar.total
    save_model(trained, out)
    v = trained.validation
    stored = (
        register(out, args.name or out.stem, args.database_url, args.activate)
        if args.register
        else None
    )
    if args.json:
        print(
            json.dumps(
                {
                    "model": str(out),
                    "fingerprint": trained.fingerprint,
                    "best_epoch": trained.best_epoch,
                    "epochs_run": len(trained.history),
                    "train_s": trained.train_s,
                    "validation": v,
                    "dataset": data.info,
                    "registry": stored,
                }
            )
        )
        return 0
    info = data.info
    print(
        f"{info['train_windows']} training windows from {info['train_trials']} trials, "
        f"{info['validation_windows']} validation windows from {info['validation_trials']}; "
        f"{len(trained.history)} epochs in {trained.train_s:.0f} s"
    )
    print(
        f"kept epoch {trained.best_epoch}: validation accuracy {v['accuracy'] * 100:.2f} %, "
        f"weighted F1 {v['f1_weighted'] * 100:.2f} % -> {out}"
    )
    if stored is not None:
        state_ = "active" if stored["active"] else "not active"
        print(f"registered as model {stored['id']} ({state_})")
    return 0
