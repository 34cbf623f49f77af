"""The model zoo: trained policies as folders that load in one line, with generated model cards.

``zoo.load("stack_d1/full")`` is an entry in eval mode. The parts, one module each:

- :mod:`equiform.io.entries`: the entry folder format, where entries are found by name
  (``zoo:<task>/<variant>``, ``hf:...``, a folder) and how one is read (:class:`Entry`);
- :mod:`equiform.zoo.loading`: a policy ⇄ an entry folder (:func:`save_pretrained`,
  :func:`from_pretrained`) and :func:`load_trained`, the one call that loads any trained policy by name;
- :mod:`equiform.zoo.export`: a training run → an entry, and what is measured on one (latency,
  equivariance error, the backward-compatibility reference; :func:`measure_entry` measures a
  shipped entry again);
- :mod:`equiform.zoo.cards`: model cards and the zoo table;
- :mod:`equiform.zoo.targets`: the acceptance targets a card checks.

Reproducing an entry (``equiform zoo train``) is :mod:`equiform.experiments.zoo_train`. The names
below are imported on first use, so ``equiform zoo list`` does not import torch.
"""

from __future__ import annotations

from equiform.lazy import lazy_exports

_ENTRIES = "equiform.io.entries"
_LOADING = "equiform.zoo.loading"
_CARDS = "equiform.zoo.cards"
_EXPORT = "equiform.zoo.export"
_LAZY = {
    **{n: _ENTRIES for n in ("CARD_FILE", "CONFIG_FILE", "HUB_PREFIX", "METRICS_FILE", "REFERENCE_FILE", "REPO_ROOT",
                             "STAGE_ROLES", "ZOO_ENV", "ZOO_PREFIX", "Entry", "entry_name", "entry_path", "hub_download",
                             "is_zoo_name", "list_entries", "resolve", "task_of_config", "zoo_root", "zoo_roots")},
    "list": f"{_ENTRIES}:list_entries",
    **{n: _LOADING for n in ("from_pretrained", "load", "load_trained", "load_weights", "save_pretrained", "weights_metrics",
                             "write_metrics")},
    **{n: _CARDS for n in ("EVAL_CONDITIONS", "MIN_CARD_EPISODES", "README_END", "README_START", "card_text", "eval_summary",
                           "format_table", "latency_text", "readme_table", "table_rows", "update_readme", "write_card")},
    **{n: _EXPORT for n in ("LATENCY_THREADS", "REFERENCE_SEED", "export", "find_run_config", "measure_entry",
                            "measure_equivariance", "measure_latency",
                            "read_reference", "reference_error", "store_observation", "write_reference")},
    "wilson_interval": "equiform.stats",
}
__all__ = sorted(n for n in _LAZY if n != "list")  # zoo.list() works; `import *` does not shadow the builtin

__getattr__, __dir__ = lazy_exports(__name__, _LAZY, __all__)
