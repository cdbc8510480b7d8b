"""``companion replay LOG``: look into, re-run, republish and plot an MCAP recording.

Modes (any combination; with none, ``--info``):

* ``--info``: topics, message counts, duration, vehicles, the run's metadata (kind, seed,
  controller, particles, obstacle) and whether the file was finished or cut off (a SIGKILLed
  service leaves an unfinished file; ``companion.telemetry.logreader`` reads it up to its last whole chunk).
* ``--verify``: re-runs the controller on the recorded inputs and checks that every recorded
  setpoint comes out bit-identical (``==`` on the floats, never approximately), and the recorded
  ``estimate`` and ``plan`` messages byte-identical. See :func:`.verify.verify` for the pairing and reset
  rules. Exit 1 on a divergence.
* ``--zenoh``: republishes the recorded bytes under ``companion/<vehicle>/<topic>`` with the live
  encoding (``application/json;<schema name>``), the original spacing of the log times divided
  by ``--rate``, optionally ``--loop``-ed, cut to ``--start``/``--end`` seconds from the log
  start and to ``--topics``. Like the live service it also holds the liveliness token
  ``companion/<vehicle>/alive`` and answers the ``status`` and ``config`` queries, so
  ``companion watch`` shows a replay as it showed the run. See :func:`.republish.republish`.
* ``--foxglove [HOST:]PORT``: serves the recording to Foxglove (or Lichtblick) on a WebSocket
  (``companion.telemetry.foxglove``; default 127.0.0.1:8765): every recorded message on its MCAP
  channel ``/<vehicle>/<topic>`` with its schema, its exact bytes and its recorded log time, paced
  and cut as for ``--zenoh`` (``--rate``, ``--loop``/``--loops``, ``--start``/``--end``,
  ``--topics``, ``--wait``; all vehicles of the log unless ``--vehicle``). See
  :func:`.foxglove.serve_foxglove`.
* ``--plot FILE.png``: the figure ``simulate --plot`` draws (companion.telemetry.plot.plot_run).

``--json`` prints one JSON object: the mode's object when one mode is chosen, otherwise
``{"info": ..., "verify": ..., "zenoh": ..., "foxglove": ..., "plot": ...}``. A missing, unreadable or
foreign file is one error line and exit code 2.

Measured on this shared 2-core machine (simple scenario, one lap, 659-689 steps): ``--verify``
runs at about 26 setpoints/s with 300 particles and 12 setpoints/s with the default 5000, i.e. at
the speed of ``simulate`` itself (the controller step is the cost; rebuilding the estimate and
plan messages for the comparison adds ~3 ms per step). A ``simulate`` log takes about 5.0 MB per
minute of flight at 10 Hz (nearly all of it ``scene``), whatever the particle count.

One module per mode: :mod:`.info`, :mod:`.verify`, :mod:`.republish` (``--zenoh``), :mod:`.foxglove`
and :mod:`.plot`; :mod:`.recording` holds what they share (the run metadata, the file's state, the
paced playing of a window of messages); :mod:`.cli` is the command line. Library use:
:func:`.verify.verify`, :func:`.republish.republish`, :func:`.foxglove.serve_foxglove` and
:func:`.plot.plot_log` take a path and plain arguments and return a dict; ``cli.run(args)`` is only
the edge that parses and prints.
"""
