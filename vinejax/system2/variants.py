"""The System 2 variants of the paper, from one code path (same model, losses, decoding and
search; different data and scoring):

    full   all episodes; V trained with successes and failures; the search scores by V
    tree   successful episodes only; no value loss; the search scores by LM confidence
    chain  successful episodes only; no value loss; one greedy edge per round, no branching
"""

from __future__ import annotations

import dataclasses
import enum

import numpy as np

from vinejax.system2.base import SearchConfig
from vinejax.system2.losses import LossConfig


class Variant(enum.Enum):
    FULL = "full"
    TREE = "tree"
    CHAIN = "chain"


def variant(name: str | Variant) -> Variant:
    """The Variant of a name (ValueError names a bad one)."""
    if isinstance(name, Variant):
        return name
    known = [v.value for v in Variant]
    if name not in known:
        raise ValueError(f"unknown System 2 variant {name!r}; known: {', '.join(known)}")
    return Variant(name)


def successful_only(v: str | Variant) -> bool:
    """Whether the variant trains on successful episodes only (Tree, Chain)."""
    return variant(v) is not Variant.FULL


def select_episodes(v: str | Variant, success: np.ndarray, episodes: np.ndarray) -> np.ndarray:
    """The data filter: the episode indices (of `episodes`) the variant trains on.
    success: bool[E] of the whole dataset."""
    episodes = np.asarray(episodes)
    if successful_only(v):
        episodes = episodes[np.asarray(success)[episodes]]
    return episodes


def loss_config(v: str | Variant, base: LossConfig = LossConfig()) -> LossConfig:
    """The losses of the variant: without failures V carries no signal, so Tree and Chain
    train no value."""
    if successful_only(v):
        return dataclasses.replace(base, value_weight=0.0)
    return base


def search_config(v: str | Variant, base: SearchConfig) -> SearchConfig:
    """The search of the variant from a base config (its sizes and alpha).

    Chain keeps the base's beam (J = its proposals, or K): it takes the most probable of
    J beams, where one beam is token-greedy decoding, which can miss the most probable
    edge (a verb whose mass is split over several objects loses to a verb with one): on
    a drawer root node under 12 random tiny models, beam 0 of J = 1 was not the most
    probable valid edge in 5, that of J = 4 in none."""
    v = variant(v)
    if v is Variant.CHAIN:
        beams = base.num_proposals
        return dataclasses.replace(base, variant="chain", frontier=1, width=1, proposals=beams)
    return dataclasses.replace(base, variant=v.value)
