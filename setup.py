"""Packaging detail pyproject.toml cannot express: the top-level `configs/` directory ships
inside the wheel as the data package `companion.configs`, so an installed `ibvs` finds its
default configs (`companion.config.CONFIG_DIR`) without a source tree. Everything else about
the build is in pyproject.toml."""

from setuptools import find_namespace_packages, setup

setup(
    packages=[*find_namespace_packages(include=["companion*", "sim*"]), "companion.configs"],
    package_dir={"companion.configs": "configs"},
)
