"""viz: `kippo view`, a browser viewer (viser) for kippo checkpoints: rollouts (MuJoCo bodies or
Box2D frames), the learned model's predictions (ghost body, curves, latent branch) and its
latent dynamics (spectrum, error vs horizon). Data and analyses come from koopman_tools.

Modules: cli (the command), app (server and render loop), mujoco_scene / shapes (bodies from
geoms), box2d_frames (replayed rgb frames), timeline, panels (charts), latent_view, data and
analysis (the koopman_tools calls)."""
