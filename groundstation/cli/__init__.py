"""The ``groundstation`` command line: the parser and dispatch (:mod:`.main`) and the
commands that fly, replay and train through the station (:mod:`.station_commands`)."""

from groundstation.cli.main import main

__all__ = ["main"]
