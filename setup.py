"""The shipped configs live at the repository's top (``configs/``) and install as the package
``quadcommon.configs`` (docs/architecture.md); everything else is in pyproject.toml."""

from setuptools import find_packages, setup

setup(
    packages=[
        *find_packages(include=["groundstation*", "firmware_sim*", "quadcommon*"]),
        "quadcommon.configs",
    ],
    package_dir={"quadcommon.configs": "configs"},
)
