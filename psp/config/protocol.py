"""The typed training config and its protocol (method section 11): which humans train, which test.

    cfg = typed(OmegaConf.load("runs/<run>/config.yaml"))   # unknown keys / wrong types fail here
    protocol = resolve_protocol(cfg)                          # Protocol("individual", ("Duke",), ...)
"""

from __future__ import annotations

from dataclasses import dataclass

from omegaconf import DictConfig, OmegaConf

from psp.config.renamed import rename_filter_keys
from psp.config.schema import PROTOCOLS, TrainConfig

# the base config alone is no recipe (conf/config.yaml sets protocol: null): each conf/experiment/*.yaml sets one
NO_EXPERIMENT = ("no experiment chosen: add +experiment=individual human=<name> (or +experiment=crossval "
                 "holdout=<name>, +experiment=smoke, +experiment=individual_cpu; conf/experiment/ lists them)")


def typed(cfg: DictConfig | dict) -> DictConfig:
    """Merge ``cfg`` onto the ``TrainConfig`` schema: unknown keys and wrong types fail here
    with the key's full name (Hydra does the same at composition; this covers saved configs). The
    filter's earlier key names are read under the current ones first (``psp.config.renamed``)."""
    schema = OmegaConf.structured(TrainConfig)
    merged = OmegaConf.merge(schema, rename_filter_keys(cfg))
    OmegaConf.set_struct(merged, True)
    return merged


@dataclass(frozen=True)
class Protocol:
    """Which humans train and which test (method section 11)."""

    name: str
    train_humans: tuple[str, ...]
    eval_humans: tuple[str, ...]
    augment: bool  # per-axis scaling augmentation at every reset (crossval)

    @property
    def tag(self) -> str:
        return self.eval_humans[0] if len(self.eval_humans) == 1 else "+".join(self.eval_humans)


def resolve_protocol(cfg: DictConfig) -> Protocol:
    """Check ``protocol``/``human``/``holdout`` against the anatomy's humans (``anatomy.humans``); a config
    without a protocol (no ``+experiment=...`` chosen) is refused with the override that fixes it."""
    if cfg.protocol is None:
        raise ValueError(NO_EXPERIMENT)
    if cfg.protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {PROTOCOLS}, got {cfg.protocol!r}")
    pool = [str(h) for h in (cfg.anatomy or {}).get("humans", [])]
    if not pool:
        raise ValueError("anatomy.humans is empty: the anatomy config must list the humans it can build")
    if cfg.protocol == "crossval":
        if cfg.holdout is None:
            raise ValueError(
                f"crossval needs the held-out human: +experiment=crossval holdout=<one of {pool}>"
            )
        if cfg.holdout not in pool:
            raise ValueError(f"holdout={cfg.holdout!r} is not an available human; choose one of {pool}")
        others = tuple(h for h in pool if h != cfg.holdout)
        if not others:
            raise ValueError(f"crossval needs at least two humans in anatomy.humans, got {pool}")
        return Protocol("crossval", others, (cfg.holdout,), augment=True)
    if cfg.human is None:
        raise ValueError(
            f"{cfg.protocol} needs the human to train and test on: "
            f"+experiment={cfg.protocol} human=<one of {pool}>"
        )
    if cfg.human not in pool:
        raise ValueError(f"human={cfg.human!r} is not an available human; choose one of {pool}")
    return Protocol(cfg.protocol, (cfg.human,), (cfg.human,), augment=False)
