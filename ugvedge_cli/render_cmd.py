"""`ugvedge render`: a top-down picture (PNG, optional GIF) of one episode."""

from __future__ import annotations

import typer

from ugvedge_cli.common import fail, settings_from, write_json


def render_command(
    ctx: typer.Context,
    seed: int = typer.Option(..., "--seed", help="episode seed (layout and start pose)"),
    controller: str = typer.Option("expert", "--controller", help="controller name (expert, ...)"),
    out: str = typer.Option(..., "--out", help="PNG path"),
    gif: str | None = typer.Option(None, "--gif", help="also write an animated GIF here"),
    gif_every: int = typer.Option(5, "--gif-every", min=1, help="GIF: one frame every N slots"),
    delay_ms: float = typer.Option(0.0, "--delay-ms", min=0.0, help="command latency (sim time)"),
    px_per_m: float = typer.Option(40.0, "--px-per-m", min=5.0, max=200.0, help="image scale"),
    json_path: str | None = typer.Option(
        None, "--json", help="episode summary JSON ('-' = stdout)"
    ),
) -> None:
    """Run one episode and draw both UGVs' and the box's trajectories over a top-down view."""
    if not out.lower().endswith(".png"):
        fail(f"--out must be a .png path, got {out!r}")
    if gif is not None and not gif.lower().endswith(".gif"):
        fail(f"--gif must be a .gif path, got {gif!r}")
    s = settings_from(ctx)
    from simulator.episodes import CONTROLLERS, run_episode  # imports pybullet quietly
    from simulator.quiet import quiet_stdout

    if controller not in CONTROLLERS:
        fail(f"unknown --controller {controller!r}; known: {', '.join(sorted(CONTROLLERS))}")
    with quiet_stdout():
        from simulator.episodes import Trajectory
        from simulator.render import draw_trail, episode_figure, save_gif, topdown_rgb
        from simulator.world import WarehouseWorld

        world = WarehouseWorld(s.sim)
    gif_scale = min(px_per_m, 20.0)
    shots: list[tuple[int, object]] = []  # (slot, top-down frame) for the GIF

    def capture(w: WarehouseWorld, _state: object) -> None:
        if gif is not None and w.slot % gif_every == 0:
            shots.append((w.slot, topdown_rgb(w, px_per_m=gif_scale)))

    try:
        ctrl = CONTROLLERS[controller](s.sim)
        with quiet_stdout():
            result = run_episode(
                world, ctrl, seed, delay_s=delay_ms / 1000.0, record=True, on_slot=capture
            )
            background = topdown_rgb(world, px_per_m=px_per_m)
            if gif is not None:
                shots.append((result.slots, topdown_rgb(world, px_per_m=gif_scale)))
        layout, tr = world.layout, result.trajectory
        assert layout is not None and tr is not None
        path = episode_figure(background, layout, result, out)
        typer.echo(f"{result.reason} after {result.slots} slots -> {path}", err=True)
        if gif is not None:
            drawn = []
            for slot, frame in shots:
                n = slot + 1
                part = Trajectory(tr.t[:n], tr.front[:n], tr.rear[:n], tr.box[:n])
                drawn.append(draw_trail(frame, layout, part))  # type: ignore[arg-type]
            gif_path = save_gif(drawn, gif, fps=min(20.0, 20.0 / gif_every))
            typer.echo(f"GIF of {len(drawn)} frames -> {gif_path}", err=True)
    finally:
        world.close()
    write_json(result.summary(), json_path)
