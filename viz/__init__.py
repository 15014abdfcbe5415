"""viz: `kippo view`, a browser viewer (viser) for kippo checkpoints: rollouts (MuJoCo bodies or
Box2D frames), the learned model's predictions (ghost body, curves, latent branch), its latent
dynamics (spectrum, error vs horizon) and how they emerged over the training (training panel;
`--follow` on a run still training). Data and analyses come from koopman_tools.

Modules: cli (the command), app (server, render loop, the parts), parts (what a part of the viewer
is), scenes/ (the 3D scene, one class per kind: MuJoCo bodies, Box2D frames, none), panels/ (the
side panels, prediction first, one module each, listed in viz.panels.PANELS), follow (--follow's
checkpoint poller), mujoco_scene / shapes (bodies from geoms), box2d_frames (replayed rgb
frames), timeline, latent_view, training_plots (the training panel's figures), data and analysis
(the koopman_tools calls), bench (start-up time, docs/benchmarks.md)."""
