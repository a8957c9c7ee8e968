"""Argument types that load what they check: a capture's metadata, a checkpoint's weights, a DQNConfig override,
a --randomise list. They sit above the modules they import (facefind_common.utils.cliargs holds the plain ones);
each imports on use, so `--help` and one-line errors stay instant (importing facefind_common.sim loads pybullet,
whose banner would put a second line on every error)."""

from __future__ import annotations

import re
from pathlib import Path

from facefind_common.utils.cliargs import arg_type, check_mcap, existing_dir


def check_capture(path: Path) -> None:
    """ValueError unless `path` is a facefind capture with its metadata (dataset.read_meta: a capture cut
    short has lost it). The poses themselves are checked when the command loads them."""
    check_mcap(path)
    from facefind_common.envs.dataset import DatasetError, read_meta

    try:
        read_meta(path)
    except DatasetError as e:
        cause = e.__cause__
        if cause is None:  # read_meta's own words: no capture metadata, another format version, ...
            raise ValueError(str(e)) from None
        # mcap's own words for a cut file are about record lengths and opcodes; say what it means
        raise ValueError(f"{path}: truncated or corrupt capture: its metadata at the end of the file cannot be "
                         f"read ({type(cause).__name__}); render it again with facefind capture") from None


@arg_type
def capture_file(text: str) -> Path:
    check_capture(Path(text))
    return Path(text)


@arg_type
def weights(text: str) -> str:
    """--weights/--init: a checkpoint file, a run folder or pretrained:NAME whose online network reads
    (imports torch, only when the flag is given); returns the text."""
    from facefind_common.rl.checkpoint import CheckpointError, online_weights
    from facefind_common.rl.pretrained import resolve_weights

    try:
        online_weights(resolve_weights(text))
    except (CheckpointError, FileNotFoundError) as e:
        raise ValueError(str(e)) from None
    return text


@arg_type
def train_run(text: str) -> Path:
    """facefind train --resume RUN_DIR: a folder with the config.json that `facefind train` wrote."""
    path = existing_dir(text)
    if not (path / "config.json").is_file():
        raise ValueError(f"{path}: not a facefind train run folder (no config.json)")
    return path


def randomise(text: str):
    """--randomise KEY=VALUE,...: facefind_common.sim.randomise.Randomisation. Imported on use: importing
    facefind_common.sim loads pybullet, whose banner would put a second line on every error."""
    from facefind_common.sim.randomise import randomise_arg

    return randomise_arg(text)


# -- DQNConfig overrides -------------------------------------------------------------------------------------
@arg_type
def dqn_override(text: str) -> str:
    """--set KEY=VALUE: the key a DQNConfig field, the value of its type and allowed (DQNConfig's checks);
    returns the text (the command collects them with train.parse_overrides)."""
    from facefind_common.rl.dqn import DQNConfig
    from facefind_common.rl.train import parse_overrides

    try:
        DQNConfig(**parse_overrides([text]))
    except ValueError as e:  # argparse already says "argument --set:"
        raise ValueError(re.sub(r"^--set:? ", "", str(e))) from None
    return text
