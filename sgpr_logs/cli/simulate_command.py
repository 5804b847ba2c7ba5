"""`sgpr-logs simulate`: write a simulated labelled LiDAR drive (and optionally a preview image)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from sgpr_logs.cli.app import app


@app.command("simulate")
def simulate_command(
    output: Annotated[
        Path | None, typer.Option("--output", "-o", help="Log to write (.mcap or .bag).")
    ] = None,
    fmt: Annotated[
        str | None, typer.Option("--format", help="mcap (ROS 2) or bag (ROS 1); default from -o's suffix.")
    ] = None,
    seed: Annotated[
        int, typer.Option("--seed", help="Seed of the drive (and the town unless --town-seed).")
    ] = 0,
    town_seed: Annotated[int | None, typer.Option("--town-seed", help="Seed of the town alone.")] = None,
    length: Annotated[float, typer.Option("--length", help="Drive length in metres.")] = 2000.0,
    speed: Annotated[float, typer.Option("--speed", help="Cruise speed in m/s (slower in turns).")] = 9.0,
    beams: Annotated[int, typer.Option("--beams", help="LiDAR beams.")] = 64,
    columns: Annotated[int, typer.Option("--columns", help="Columns per revolution.")] = 2048,
    rate: Annotated[float, typer.Option("--rate", help="Sweeps per second.")] = 10.0,
    fov_up: Annotated[float, typer.Option("--fov-up", help="Highest beam elevation, degrees.")] = 3.0,
    fov_down: Annotated[float, typer.Option("--fov-down", help="Lowest beam elevation, degrees.")] = -25.0,
    max_range: Annotated[float, typer.Option("--max-range", help="Maximum range in metres.")] = 80.0,
    range_noise: Annotated[float, typer.Option("--range-noise", help="Range noise std, metres.")] = 0.02,
    dropout: Annotated[float, typer.Option("--dropout", help="Share of returns lost at random.")] = 0.02,
    occlusion_deg: Annotated[
        float, typer.Option("--occlusion-deg", help="Blocked sector behind the sensor.")
    ] = 0.0,
    quantize: Annotated[
        float, typer.Option("--quantize", help="Round coordinates to this step (m); 0 off.")
    ] = 0.0,
    label_noise: Annotated[
        float, typer.Option("--label-noise", help="Share of points mislabelled (0..1).")
    ] = 0.0,
    change_share: Annotated[float, typer.Option("--change-share", help="Parked vehicles that change.")] = 0.3,
    aliasing: Annotated[
        float,
        typer.Option(
            "--aliasing",
            help="Share of blocks (0..1) that repeat a layout: look-alike streets. Up to 0.25 they copy "
            "other blocks of the town; beyond, designs of a fixed library shared by all towns.",
        ),
    ] = 0.25,
    loop_blocks: Annotated[
        str, typer.Option("--loop-blocks", help="Revisited loop size in blocks, WxH.")
    ] = "1x1",
    route: Annotated[
        str | None,
        typer.Option(
            "--route",
            help="Route parts driven once, comma-separated (loop-ccw, loop-cw, excursion, detour); "
            "default: loop, excursion, reverse loop, ... repeated to --length.",
        ),
    ] = None,
    block_size: Annotated[
        str, typer.Option("--block-size", help="Street spacing range in metres, MIN-MAX.")
    ] = "70-125",
    zstd_level: Annotated[
        int | None, typer.Option("--zstd-level", help="MCAP chunk compression level (default 3).")
    ] = None,
    preview: Annotated[
        Path | None, typer.Option("--preview", help="Write a bird's-eye PNG of a scan and the route.")
    ] = None,
    preview_scan: Annotated[
        int | None, typer.Option("--preview-scan", help="Scan shown in the preview.")
    ] = None,
) -> None:
    """Simulate a drive through a procedural town with a rotating LiDAR (labels, poses, TF)."""
    from dataclasses import replace

    from sgpr_logs.errors import ConfigError
    from sgpr_logs.simulation import DriveConfig, LidarConfig, SimConfig, TownConfig, simulate

    if output is None and preview is None:
        raise ConfigError("nothing to write", option="-o OUT.mcap or --preview PNG")
    if fmt is None:
        fmt = "bag" if output is not None and output.suffix == ".bag" else "mcap"
    try:
        lw, lh = (int(v) for v in loop_blocks.lower().split("x"))
    except ValueError:
        raise ConfigError(f"loop size {loop_blocks!r} is not WxH", option="--loop-blocks") from None
    try:
        bmin, bmax = (float(v) for v in block_size.split("-"))
    except ValueError:
        raise ConfigError(f"block size {block_size!r} is not MIN-MAX", option="--block-size") from None
    if not 20.0 <= bmin <= bmax:
        raise ConfigError(f"block size {block_size!r}: need 20 <= MIN <= MAX", option="--block-size")
    parts = None if route is None else tuple(p.strip() for p in route.split(",") if p.strip())
    cfg = SimConfig(
        seed=seed,
        town_seed=town_seed,
        town=replace(
            TownConfig(),
            change_share=change_share,
            block_min_m=bmin,
            block_max_m=bmax,
            repeated_block_share=aliasing,
        ),
        lidar=LidarConfig(
            beams=beams,
            columns=columns,
            fov_up_deg=fov_up,
            fov_down_deg=fov_down,
            max_range_m=max_range,
            range_noise_m=range_noise,
            dropout=dropout,
            occlusion_deg=occlusion_deg,
            rate_hz=rate,
            quantize_m=quantize,
        ),
        drive=DriveConfig(length_m=length, speed_mps=speed, loop_blocks=(lw, lh), route=parts),
        label_noise=label_noise,
    )
    if output is not None:
        summary = simulate(cfg, output, fmt=fmt, zstd_level=zstd_level)
        typer.echo(
            f"wrote {summary.path}: {summary.scans} scans, {summary.points} points, "
            f"{summary.duration_s:.1f} s, {summary.length_m:.0f} m",
            err=True,
        )
    if preview is not None:
        from sgpr_logs.simulation.preview import render_preview

        render_preview(cfg, preview, scan=preview_scan)
        typer.echo(f"wrote {preview}", err=True)
