"""LeRobot interop: the tabletop suite as a `lerobot-eval` env plugin, and LeRobot policies as peers.

`lerobot-eval --env.discover_packages_path=dreamfoca.interop --env.type=dreamfoca ...`: LeRobot's plugin
loader imports this package and every submodule, so `env_config` registers the `dreamfoca` EnvConfig and
`gym_env` one gym id per task. LeRobot 0.4.4 auto-imports installed plugins only for robots, cameras,
teleoperators and policies (by distribution name), so an env plugin is found through that flag. In-process,
import `dreamfoca.interop.env_config`. This file stays import-light: the runner imports the package at start.
"""
