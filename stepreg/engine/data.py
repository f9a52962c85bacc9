"""Training data: datasets by name, the deterministic training set and the step-indexed
batch sampler, so that a resumed run sees exactly the data stream of an uninterrupted one."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler, Subset, default_collate

from stepreg import _checks
from stepreg.data import ETH3D, KITTI, Middlebury, SceneFlow, StereoAugmentor, SyntheticStereo
from stepreg.data.augment import SparseStereoAugmentor
from stepreg.data.datasets import read_edge_map, sparsify_sample

__all__ = [
    "DATASETS",
    "SYNTHETIC",
    "SYNTHETIC_SETS",
    "SPARSE_DATASETS",
    "SPARSIFY_MODES",
    "derive_seed",
    "build_dataset",
    "build_augmentor",
    "training_sets",
    "TrainingSet",
    "UnreadableSample",
    "collate",
    "StepBatchSampler",
]

#: The synthetic sets: name -> (SyntheticStereo parameter set, seed offset of its scenes).
SYNTHETIC_SETS: Dict[str, Tuple[str, int]] = {
    "synthetic": ("source_domain", 0),  # the training domain
    "synthetic_val": ("validation_domain", 7),  # the same, with held-out photos as textures
    "synthetic_target": ("target_domain", 1),  # the designed target domain (cross-domain tests)
}
#: The names of the synthetic sets.
SYNTHETIC = tuple(SYNTHETIC_SETS)
#: Every ``--dataset`` value: the synthetic sets and the real layouts.
DATASETS = SYNTHETIC + ("sceneflow", "kitti2012", "kitti2015", "middlebury", "eth3d")
VAL_SEED_OFFSET = 1_000_003  # held-out scenes ("val" split): seeds no training run draws
#: The real layouts whose ground truth is sparse (KITTI-like).
SPARSE_DATASETS = ("kitti2012", "kitti2015", "middlebury", "eth3d")
#: How sparse ground truth is drawn from a dense map: anew for each sample ("fresh") or once per scene ("fixed").
SPARSIFY_MODES = ("fresh", "fixed")


def derive_seed(*keys: int) -> int:
    """A 63-bit seed from integer keys (``numpy.random.SeedSequence``)."""
    return int(np.random.SeedSequence([int(k) & 0xFFFFFFFFFFFFFFFF for k in keys]).generate_state(1, np.uint64)[0] >> 1)


def build_dataset(
    name: str,
    root: Optional[Union[str, Path]] = None,
    *,
    split: str = "train",
    size: Sequence[int] = (64, 128),
    num_samples: int = 1000,
    seed: int = 0,
    edge_root: Optional[Union[str, Path]] = None,
    overrides: Optional[Mapping[str, Any]] = None,
) -> Dataset:
    """A dataset by name, raw (no augmentation).

    Args:
        name: one of ``DATASETS`` (the synthetic sets: :data:`SYNTHETIC_SETS`).
        root: the dataset folder (required for the real ones).
        split: ``"train"`` or ``"val"`` (synthetic: held-out scenes; SceneFlow: its TEST
            split; the other real sets have one: :func:`training_sets` holds out their last items).
        size, num_samples, seed: the synthetic scenes' (H, W), number and seed.
        edge_root: DAPE pseudo labels for the real readers (synthetic: :class:`TrainingSet`).
        overrides: parameters of a synthetic set's scenes that replace its domain's.

    Raises ``FileNotFoundError`` for missing data and ``ValueError`` for bad arguments
    (``overrides`` for a real set among them).

    Example:
        >>> from stepreg import engine
        >>> scenes = engine.build_dataset("synthetic", split="val", size=(32, 64), num_samples=2, seed=1)
        >>> len(scenes), sorted(scenes[0])
        (2, ['disp', 'left', 'name', 'nocc', 'right', 'valid'])
        >>> scenes[0]["left"].shape, scenes[0]["disp"].shape   # images in 0-255, disparity in px
        (torch.Size([3, 32, 64]), torch.Size([1, 32, 64]))
    """
    _checks.one_of("dataset", name, DATASETS)
    _checks.one_of("split", split, ("train", "val"))
    if name in SYNTHETIC_SETS:
        params, offset = SYNTHETIC_SETS[name]
        seed = seed + offset + (VAL_SEED_OFFSET if split == "val" else 0)
        return getattr(SyntheticStereo, params)(num_samples, size=(int(size[0]), int(size[1])), seed=seed,
                                                **dict(overrides or {}))
    if overrides:
        raise ValueError(f"overrides are parameters of the synthetic sets, not of {name!r}")
    if root is None:
        raise ValueError(f"dataset {name!r} needs a root folder (--root)")
    if name == "sceneflow":
        return SceneFlow(root, split="train" if split == "train" else "test", edge_root=edge_root)
    if name in ("kitti2012", "kitti2015"):
        return KITTI(root, year=int(name[-4:]), edge_root=edge_root)
    if name == "middlebury":
        return Middlebury(root, edge_root=edge_root)
    return ETH3D(root, edge_root=edge_root)


def build_augmentor(crop: Sequence[int], sparse: bool):
    """Upstream-style augmentation to a ``crop`` (H, W), dense or ``sparse``."""
    crop = (int(crop[0]), int(crop[1]))
    if min(crop) < 8:
        raise ValueError(f"crop must be at least 8 x 8, got {crop}")
    return (SparseStereoAugmentor if sparse else StereoAugmentor)(crop, min_scale=-0.2, max_scale=0.4)


def _sample_name(dataset: Dataset, index: int) -> Optional[str]:
    """Name of item ``index`` without loading it, where the dataset allows."""
    if isinstance(dataset, Subset):
        return _sample_name(dataset.dataset, dataset.indices[index])
    if isinstance(dataset, SyntheticStereo):
        return f"synthetic/{int(index) % len(dataset):06d}"
    records = getattr(dataset, "records", None)
    return None if records is None else records[index].name


class UnreadableSample(ValueError):
    """A training item whose files cannot be read: the message names the file and the reason."""


READ_ERRORS = (ValueError, OSError)  # what reading an item's files raises; anything else is a bug
_MAX_REPLACEMENTS = 16  # skip_unreadable: the next items tried before giving up on a batch entry


def describe_read_error(err: BaseException, name: Optional[str]) -> str:
    """One line for an error reading item ``name``: the error's text, with its file."""
    text = str(err)
    filename = getattr(err, "filename", None)
    if filename is not None and str(filename) not in text:
        text = f"{filename}: {text}"
    return f"{text} (item {name})" if name and name not in text else text


class TrainingSet(Dataset):
    """Deterministic training items around a raw dataset, addressed by ``(epoch, index)``
    (what :class:`StepBatchSampler` yields; an int means epoch 0): augmentation and DAPE
    sparsification (``"fixed"``: one mask per sample, before augmentation; ``"fresh"``: a
    new one per load, after it) draw from seeds derived from the keys, never from global
    state, so an item is the same in every process, worker and run.

    ``edge_root``: pseudo labels ``edge_root / f"{name}.png"`` for items that carry no
    ``"edge"`` (checked to exist). ``skip_unreadable``: an item whose files cannot be read
    is replaced by the next readable one; default: the item is ``{"unreadable": [message]}``
    and :func:`~stepreg.engine.fit` raises :class:`UnreadableSample`. Items: ``left``,
    ``right``, ``disp``, ``valid``, ``edge`` (with edges), ``unreadable`` (the messages).
    """

    KEYS = ("left", "right", "disp", "valid", "edge")

    def __init__(self, base: Dataset, *, augmentor: Optional[Callable] = None, seed: int = 0,
                 edge_root: Optional[Union[str, Path]] = None, sparsify: Optional[str] = None,
                 sparsify_t: float = 0.25, sparsify_keep: float = 0.5, skip_unreadable: bool = False) -> None:
        self.skip_unreadable = bool(skip_unreadable)
        if sparsify not in (None,) + SPARSIFY_MODES:
            raise ValueError(f"sparsify must be None or one of {SPARSIFY_MODES}, got {sparsify!r}")
        self.base, self.augmentor, self.seed = base, augmentor, int(seed)
        self.edge_root = None if edge_root is None else Path(edge_root)
        self.sparsify, self.sparsify_t, self.sparsify_keep = sparsify, float(sparsify_t), float(sparsify_keep)
        if self.edge_root is not None:
            if not self.edge_root.is_dir():
                raise FileNotFoundError(f"no such directory: {self.edge_root}")
            for i in sorted({0, len(base) - 1}):
                name = _sample_name(base, i)
                if name is not None and not (self.edge_root / f"{name}.png").is_file():
                    raise FileNotFoundError(f"no pseudo label for sample {name}: {self.edge_root / (name + '.png')}")

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, key) -> dict:
        epoch, index = (0, key) if isinstance(key, int) else (int(key[0]), int(key[1]))
        problems: List[str] = []
        for attempt in range(_MAX_REPLACEMENTS + 1):
            i = (index + attempt) % len(self.base)
            try:
                sample = dict(self.base[i])
                if "edge" not in sample and self.edge_root is not None:
                    sample["edge"] = read_edge_map(self.edge_root / f"{sample['name']}.png", sample["disp"].shape[-2:])
            except READ_ERRORS as err:
                problems.append(describe_read_error(err, _sample_name(self.base, i)))
                if not self.skip_unreadable:
                    return {"unreadable": problems}
                continue
            if self.sparsify == "fixed":
                generator = torch.Generator().manual_seed(derive_seed(self.seed, i, 2))
                sparsify_sample(sample, t=self.sparsify_t, keep=self.sparsify_keep, generator=generator)
            if self.augmentor is not None:
                rng = np.random.default_rng(np.random.SeedSequence([self.seed, epoch, i]))
                sample = self.augmentor(sample, rng=rng)
            if self.sparsify == "fresh":
                generator = torch.Generator().manual_seed(derive_seed(self.seed, epoch, i, 1))
                sparsify_sample(sample, t=self.sparsify_t, keep=self.sparsify_keep, generator=generator)
            out = {k: sample[k] for k in self.KEYS if k in sample}
            out["valid"] = out["valid"].bool()
            if problems:
                out["unreadable"] = problems
            return out
        problems.append(f"and the next {_MAX_REPLACEMENTS} items are unreadable too")
        return {"unreadable": problems}


def collate(items: Sequence[Mapping[str, Any]]) -> Dict[str, Any]:
    """A batch of :class:`TrainingSet` items: their tensors stacked and ``unreadable``, every
    item's messages (``unreadable`` alone when an item could not be read)."""
    problems = [msg for item in items for msg in item.get("unreadable", ())]
    if any(set(item) == {"unreadable"} for item in items):
        return {"unreadable": problems}
    batch = default_collate([{k: v for k, v in item.items() if k != "unreadable"} for item in items])
    batch["unreadable"] = problems
    return batch


def training_sets(
    name: str,
    root: Optional[Union[str, Path]] = None,
    *,
    crop: Sequence[int],
    seed: int = 0,
    num_samples: int = 1000,
    val_samples: int = 16,
    augment: bool = True,
    edge_root: Optional[Union[str, Path]] = None,
    sparsify: Optional[str] = None,
    skip_unreadable: bool = False,
) -> Tuple["TrainingSet", Optional[Dataset]]:
    """``(training set, validation set or None)`` of a training run on dataset ``name``.

    The training set is a :class:`TrainingSet` over :func:`build_dataset` (a synthetic set:
    ``num_samples`` scenes of size ``crop``), augmented to ``crop`` when ``augment``. The
    validation set (``val_samples > 0``): held-out synthetic scenes, SceneFlow's TEST split,
    or the last ``val_samples`` items of another real set (at least one stays for training), raw.

    Raises ``ValueError`` for ``augment=False`` with a real set, ``FileNotFoundError`` for
    missing data or labels.
    """
    crop = (int(crop[0]), int(crop[1]))
    synthetic = name in SYNTHETIC_SETS
    if not augment and not synthetic:
        raise ValueError("a real dataset needs augmentation (its images must be cropped to the training crop)")
    train = build_dataset(name, root, split="train", size=crop, num_samples=num_samples, seed=seed,
                          edge_root=None if synthetic else edge_root)
    val = None
    if val_samples > 0:
        if synthetic:
            val = build_dataset(name, split="val", size=crop, num_samples=val_samples, seed=seed)
        elif name == "sceneflow":
            val = build_dataset("sceneflow", root, split="val")
        elif len(train) < 2:
            val = train
        else:
            k = max(1, min(int(val_samples), len(train) - 1))
            train, val = Subset(train, range(len(train) - k)), Subset(train, range(len(train) - k, len(train)))
    augmentor = build_augmentor(crop, sparse=name in SPARSE_DATASETS or sparsify == "fixed") if augment else None
    train = TrainingSet(train, augmentor=augmentor, seed=seed, edge_root=edge_root if synthetic else None,
                        sparsify=sparsify, skip_unreadable=skip_unreadable)
    return train, val


class StepBatchSampler(Sampler):
    """The batches of a run, one per optimisation step, deterministic in ``(seed, step)``.

    Epoch ``e`` is a permutation seeded by ``(seed, e)`` (its last incomplete batch
    dropped); step ``s`` takes global batch ``s % (n // B)`` of epoch ``s // (n // B)``
    (``B``: ``batch_size``, divisible by ``world_size``) and yields this rank's contiguous
    share as ``(epoch, index)`` keys. DistributedSampler's role, but a run resumed at
    ``start_step`` sees exactly the stream of an uninterrupted one, and the ranks' shares
    make up the batch of a single process.
    """

    def __init__(self, num_samples: int, batch_size: int, *, seed: int, num_steps: int, start_step: int = 0,
                 rank: int = 0, world_size: int = 1) -> None:
        if batch_size < 1 or batch_size % world_size:
            raise ValueError(f"batch_size ({batch_size}) must be a positive multiple of world_size ({world_size})")
        if num_samples < batch_size:
            raise ValueError(f"the dataset has {num_samples} samples, fewer than the batch size {batch_size}")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank must be in [0, {world_size}), got {rank}")
        self.num_samples, self.batch_size, self.seed = int(num_samples), int(batch_size), int(seed)
        self.num_steps, self.start_step = int(num_steps), int(start_step)
        self.rank, self.world_size = int(rank), int(world_size)

    def state_dict(self) -> Dict[str, int]:
        return {"seed": self.seed, "batch_size": self.batch_size, "num_samples": self.num_samples,
                "start_step": self.start_step}

    def __iter__(self) -> Iterator[List[Tuple[int, int]]]:
        share, perm_epoch = self.batch_size // self.world_size, None
        for step in range(self.start_step, self.num_steps):
            epoch, b = divmod(step, self.num_samples // self.batch_size)
            if epoch != perm_epoch:
                g = torch.Generator().manual_seed(derive_seed(self.seed, epoch, 3))
                perm, perm_epoch = torch.randperm(self.num_samples, generator=g), epoch
            first = b * self.batch_size + self.rank * share
            yield [(epoch, int(i)) for i in perm[first:first + share]]

    def __len__(self) -> int:
        return max(0, self.num_steps - self.start_step)
