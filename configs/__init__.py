"""The shipped configs, installed as the package ``quadcommon.configs`` and read through
``importlib.resources`` (docs/architecture.md)."""
