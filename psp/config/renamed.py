"""Saved configs under the filter's earlier key names, read under the current ones.

The filter's rules that read the simulator's true state carry "true" in their names; run folders
and checkpoints written before they did (the published results name them) still load:

    safety.margin_mode: forward_step   ->  safety.margin_mode: true_region
    safety.side_guard: <bool>          ->  safety.true_side_guard: <bool>

``typed`` applies ``rename_filter_keys`` to every config it types, so evaluation and resume read
an old run folder's ``config.yaml`` or checkpoint the same way; a logged note names each rename.
"""

from __future__ import annotations

import copy
import logging
from typing import Any

from omegaconf import DictConfig, OmegaConf

log = logging.getLogger("psp.config")

#: old margin_mode value -> the current one
RENAMED_MODES: dict[str, str] = {"forward_step": "true_region"}
#: old key of the safety section -> the current one
RENAMED_SAFETY_KEYS: dict[str, str] = {"side_guard": "true_side_guard"}


def rename_filter_keys(cfg: DictConfig | dict) -> DictConfig | dict:
    """``cfg`` itself when its safety section uses no earlier name, else a copy (a plain dict) with
    ``RENAMED_MODES`` and ``RENAMED_SAFETY_KEYS`` applied and one logged note per rename."""
    safety = cfg.get("safety") if isinstance(cfg, (dict, DictConfig)) else None
    if not isinstance(safety, (dict, DictConfig)):
        return cfg
    old_keys = [k for k in RENAMED_SAFETY_KEYS if k in safety]
    old_mode = safety.get("margin_mode") if safety.get("margin_mode") in RENAMED_MODES else None
    if not old_keys and old_mode is None:
        return cfg
    data: dict[str, Any] = (OmegaConf.to_container(cfg, resolve=False) if isinstance(cfg, DictConfig)
                            else copy.deepcopy(dict(cfg)))
    section = data["safety"]
    for old in old_keys:
        new = RENAMED_SAFETY_KEYS[old]
        if new in section:
            raise ValueError(f"the saved config sets both safety.{old} (its earlier name) and safety.{new}: "
                             f"keep safety.{new} only")
        section[new] = section.pop(old)
        log.info("saved config: safety.%s=%s read as safety.%s (the ablation that reads the true state)",
                 old, section[new], new)
    if old_mode is not None:
        section["margin_mode"] = RENAMED_MODES[old_mode]
        log.info("saved config: safety.margin_mode=%s read as safety.margin_mode=%s (the ablation that reads "
                 "the true tip region)", old_mode, section["margin_mode"])
    return data
