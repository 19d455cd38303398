"""Model card written next to exported weights."""
from __future__ import annotations

import datetime as _dt
import json
import os

LICENCES = {
    "anny": "anny body model (PyPI `anny`): Apache-2.0 code, CC0 MakeHuman assets - may be shipped",
    "quadrupeds": "procedural animals made by our own code (`prior/quadrupeds.py`, GPL-3.0-or-later) - may be shipped",
    "faust-registrations": "FAUST registrations: research-only - NEVER ship these weights",
}


def write_model_card(weights_path: str, stats: dict, data_stats: dict, command: str, sha256: str) -> str:
    """Write ``<weights>.md``: data source and count, architecture, steps, losses, date, command, hash.

    ``data_stats``: the training data's statistics (:func:`~.data.combined_stats`); a source
    joined by '+' lists each part's licence."""
    source = str(data_stats.get("source", "unknown"))
    licence = "; ".join(LICENCES.get(part, f"{part}: unknown") for part in source.split("+"))
    card = f"""# DiffuMatch spectral prior: {os.path.basename(weights_path)}

| field | value |
|---|---|
| file | `{os.path.basename(weights_path)}` |
| SHA-256 | `{sha256}` |
| date | {_dt.date.today().isoformat()} |
| training data | {source}: {data_stats.get('n_maps', '?')} absolute {data_stats.get('k', '?')}x{data_stats.get('k', '?')} maps from {data_stats.get('n_shapes', '?')} shapes of {data_stats.get('n_vertices', '?')} vertices (built in {float(data_stats.get('seconds', float('nan'))):.0f} s by `diffumatch prior-data`) |
| data licence | {licence} |
| architecture | DiT, patch {stats['dit']['patch']}, width {stats['dit']['width']}, depth {stats['dit']['depth']}, heads {stats['dit']['heads']}, {stats['n_parameters']} parameters |
| preconditioning / loss | {stats['precond']} |
| steps | {stats['steps']} ({stats['seconds']:.0f} s) |
| final training loss | {stats['final_train_loss']:.5f} |
| held-out loss | {stats['heldout_loss']:.5f} ({stats['n_val']} held-out maps) |
| command | `{command}` |

Loading: `diffumatch.prior.weights.load_prior(path)` reads the safetensors file (no pickle).

Raw statistics:

```json
{json.dumps(stats, indent=2)}
```
"""
    path = os.path.splitext(weights_path)[0] + ".md"
    with open(path, "w") as fh:
        fh.write(card)
    return path
