"""The one home of the test fakes: servers that behave like the real ones (run as scripts:
`python tests/fakes/<name>.py`: service, baxter_rr, std_robot_rr), an in-process fake Zenoh
node (`node.FakeNode`), lockstep fake robots speaking the real messages (`lockstep`), small
models and trajectories of the inference tests (`inference`), and a toy model kind
(`toy_kind`)."""
