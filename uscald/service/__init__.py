"""The daemon (`uscald serve`): the REST API over one calibration runner, the SQLite
history and the device links, in one asyncio process (issue 9).

Layers: `settings` (TOML + environment), `store` (SQLite, off the event loop),
`runner` (one active run as an asyncio task; safe write-back), `app` (the FastAPI app
factory and its lifespan), `sdnotify` (systemd's notify datagram), `daemon` (uvicorn in
the same loop), `models` (the REST wire models) and `client` (the API from another
process: the CLI's `uscald calibrate | status | runs | apply | rollback | report`).
Nothing here imports the emulators except the embedded lifespan, which starts
`uscald.sim.cell.EmulatedCell` and hands the daemon only its endpoints.
"""
