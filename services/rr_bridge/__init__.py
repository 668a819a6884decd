"""Robot Raconteur bridge: a real arm behind Robot Raconteur, on flextrack's Zenoh keys.

    python -m services.rr_bridge --robot baxter --url 'rr+tcp://baxter-pc:58654?service=Baxter'

See `services/rr_bridge/__main__.py` for the flags and `docs/protocol.md` for the contract.
"""
