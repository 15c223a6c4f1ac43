"""The data labd ships with: the dashboard, profiles, scenarios and the Foxglove layout.

A wheel carries them inside the package (``labd/_data/...``, mapped from the repository's
top-level folders by ``setup.py``) and they are found through ``importlib.resources``; a
checkout (editable install, or running from the source tree) has them at the top level.
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path
from typing import Literal

__all__ = ["SHIPPED_DATA", "shipped_data_dir"]

ShippedData = Literal["web", "hardware_profiles", "scenarios/paper", "scenarios/experiments",
                      "foxglove_layouts"]

#: Each shipped folder: its place in the repository (and, under ``labd/_data``, in a wheel).
SHIPPED_DATA: tuple[ShippedData, ...] = (
    "web", "hardware_profiles", "scenarios/paper", "scenarios/experiments", "foxglove_layouts")


def shipped_data_dir(name: ShippedData) -> Path:
    """The folder ``name`` as installed: inside the package if there, else the checkout's."""
    packaged = importlib.resources.files("labd").joinpath("_data", *name.split("/"))
    # Wheels install unzipped, so the Traversable is a real folder; a zipped labd would
    # need as_file() and a temporary copy, which no installer makes.
    if isinstance(packaged, Path) and packaged.is_dir():
        return packaged
    return Path(__file__).resolve().parents[2].joinpath(*name.split("/"))
