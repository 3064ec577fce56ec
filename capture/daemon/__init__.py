"""The lab capture daemon: a job queue persisted in the catalog, one hardware job at a time, an HTTP API with a live
event stream, and a status page.

Modules (import what you need; this package imports nothing heavy by itself):

- `capture.daemon.lock`: the exclusive rig lock (`<data>/daemon/rig.lock`, fcntl.flock) and the bearer token file.
- `capture.daemon.specs`: the job requests (pydantic, validated) and the capture plan of each.
- `capture.daemon.jobs`: the job queue in the catalog's `jobs` table, restart recovery.
- `capture.daemon.events`: the event hub behind the Server-Sent Events stream.
- `capture.daemon.thumbnails`: the contact sheet's latest thumbnail of every view.
- `capture.daemon.worker`: the daemon core: runs jobs on the rig, pause / resume / cancel / e-stop.
- `capture.daemon.app`: the FastAPI application (needs fastapi).
- `capture.daemon.client`: a small stdlib client (what `rig capture` uses to submit to a running daemon).

The daemon never imports `sim`: the composition root (`rig daemon`, rigctl/backends.py) passes in a `RigProvider`
that opens the devices of each job.
"""
