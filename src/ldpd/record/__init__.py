"""Recording rollouts to MCAP (Foxglove-viewable) and replaying them without the simulator.

* :class:`RunRecorder` writes ``run_dir/mcap/*.mcap``, one file per episode (or per K episodes);
* :func:`list_episodes`, :func:`load_episode`, :func:`recover` read them back, cut files too;
* :func:`render_frame`, :func:`write_video` (``ldpd.record.render``) draw them top-down;
* ``python -m ldpd.replay`` is the command line. Format and guarantees: docs/record.md.
"""

from ldpd.vocab import ACTIONS  # re-exported: ldpd.record.ACTIONS names the recorded actions

from .errors import RecordError
from .reader import EpisodeInfo, list_episodes, load_episode, recover
from .recorder import RunRecorder
from .render import render_frame, write_frame, write_video  # Pillow loads on first drawing

__all__ = ["ACTIONS", "EpisodeInfo", "RecordError", "RunRecorder", "list_episodes",
           "load_episode", "recover", "render_frame", "write_frame", "write_video"]
