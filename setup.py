"""Packaging beyond what pyproject.toml can say: the top-level data folders go into the wheel.

The repository keeps ``web/``, ``hardware_profiles/`` and ``scenarios/paper/`` at its top level
(where users edit and find them); a wheel carries them as ``labd/_data/...``, which
``labd.core.shipped_data_dir`` finds through ``importlib.resources``. Everything else is in
pyproject.toml.
"""

from setuptools import find_packages, setup

# package name in the wheel -> folder in the repository (see labd/core/_resources.py)
DATA_FOLDERS = {
    "labd._data.web": "web",
    "labd._data.hardware_profiles": "hardware_profiles",
    "labd._data.scenarios.paper": "scenarios/paper",
    "labd._data.scenarios.experiments": "scenarios/experiments",
    "labd._data.foxglove_layouts": "foxglove_layouts",
}

setup(
    packages=[*find_packages(include=["labd", "labd.*"]), *DATA_FOLDERS],
    package_dir=DATA_FOLDERS,
    package_data={
        "labd": ["py.typed"],
        "labd._data.web": ["**/*"],  # every file of the dashboard, new modules too
        "labd._data.hardware_profiles": ["*.toml"],
        "labd._data.scenarios.paper": ["*.toml"],
        "labd._data.scenarios.experiments": ["*.toml"],
        "labd._data.foxglove_layouts": ["*.json"],
    },
    include_package_data=False,
)
