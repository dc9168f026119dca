"""Simulation: randomisers and the scan (pure functions), and the one stateful MuJoCo wrapper,
``peghole.sim.workcell.Workcell`` (scene in ``scene``, hole modules and pegs in ``modules``)."""
