"""The Lab Streaming Layer outlets: the controller's records and trial events for LabRecorder
and any other LSL client, so phrilab can be recorded beside EMG, EEG, eye tracking or motion
capture in one XDF file (docs/lsl.md).

    outlet = LslOutlet(data_dir, station="lab-a", rate_hz=1000, contexts=TrialContexts(db))
    outlet.start()          # pylsl is imported here; a thread follows the shared-memory stream
    outlet.stats()          # samples and markers pushed, consumers, ...
    outlet.stop()

- `channels`: the data stream `phrilab` (type pHRI, float32, one sample per loop cycle): its
  channels, units and the samples made from records;
- `markers`: the marker stream `phrilab-events` (type Markers, irregular, one JSON string per
  trial event): which events become markers and their text;
- `context`: which participant, session, slot and condition a trial id belongs to;
- `clock`: controller time -> LSL time (liblsl's local_clock is CLOCK_MONOTONIC);
- `config`: liblsl's configuration (the machine-only one tests and benchmarks use);
- `outlet`: the thread that reads the stream (a StreamFollower, never the loop) and pushes.
"""

from server.lsl.channels import CHANNELS, DATA_NAME, DATA_TYPE
from server.lsl.context import TrialContext, TrialContexts
from server.lsl.markers import MARKER_NAME, MARKER_TYPE, MarkerMaker
from server.lsl.outlet import LslOutlet

__all__ = [
    "CHANNELS",
    "DATA_NAME",
    "DATA_TYPE",
    "MARKER_NAME",
    "MARKER_TYPE",
    "LslOutlet",
    "MarkerMaker",
    "TrialContext",
    "TrialContexts",
]
