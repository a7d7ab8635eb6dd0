"""The logbook: every run recorded in standard formats, crash-safe, and read back tolerantly.

Write a run::

    from quadcommon.logbook import RunLog, json_schema_for

    with RunLog("station", configs={"station": Path("configs/station/default.toml")},
                models={"knode": "groundstation/data/knode4_gs.json"}) as log:
        log.add_json_channel("/control/step", json_schema_for(example_step, "ControlStep"))
        log.write_pose("/mocap/cf1/pose", t_ns, p_m, q_wxyz, "world", stamp_ns=stamp_ns)
        log.write_json("/control/step", t_ns, step)        # dict or dataclass
        log.write_mavlink(packet_bytes)                    # sent and received packets

Read it back::

    from quadcommon.logbook import open_run

    run = open_run("logs/20261214-093000-station-1a2b3c")
    run.manifest["git"]["commit"], run.topics, run["/control/step"][0].data
    run.tlog()                                           # [(t_unix_s, pymavlink msg)]

Files: ``run.tlog`` (:mod:`.tlog`), ``run.mcap`` (:mod:`.mcap_writer` and
:mod:`.mcap_reader`, with :mod:`quadcommon.pose_cdr` and :mod:`.jsoncodec`),
``manifest.json`` (:mod:`.manifest`); the directory: :mod:`.run`.
Readers never raise on a damaged file: they return what precedes the damage and warn
:class:`CorruptLogWarning` with the file and offset.
"""

from quadcommon.logbook.errors import CorruptLogWarning
from quadcommon.logbook.jsoncodec import decode_record, encode_record, json_schema_for
from quadcommon.logbook.manifest import read_manifest, write_manifest
from quadcommon.logbook.mcap_reader import Record, iter_mcap, read_mcap, recover_mcap
from quadcommon.logbook.mcap_writer import McapLogWriter
from quadcommon.logbook.run import KINDS, RunLog, RunReader, make_run_id, open_run
from quadcommon.logbook.tlog import TlogWriter, read_tlog
from quadcommon.pose_cdr import PoseStamped, decode_pose, encode_pose

__all__ = [
    "KINDS",
    "CorruptLogWarning",
    "McapLogWriter",
    "PoseStamped",
    "Record",
    "RunLog",
    "RunReader",
    "TlogWriter",
    "decode_pose",
    "decode_record",
    "encode_pose",
    "encode_record",
    "iter_mcap",
    "json_schema_for",
    "make_run_id",
    "open_run",
    "read_manifest",
    "read_mcap",
    "read_tlog",
    "recover_mcap",
    "write_manifest",
]
