"""``aacvp refine-poses``: a copy of the project with bundle-adjusted poses (scene/refine.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from aacvp_cli.cli.console import stdout_console
from aacvp_cli.cli.errors import handle_errors
from aacvp_cli.cli.options import ImagesOpt, ModelOpt, ProjectArg
from aacvp_cli.errors import InputError


def register(app: typer.Typer) -> None:
    """Add the ``refine-poses`` command to ``app``."""

    @app.command("refine-poses")
    @handle_errors
    def refine_poses(
        project: ProjectArg = Path("."),
        out: Annotated[Path | None, typer.Option(
            "--out", "-o", help="The refined project to write: OUT/sparse/0 and OUT/images, a "
            "link to the images (default: PROJECT/aacvp/refined).")] = None,
        images: ImagesOpt = None,
        model: ModelOpt = None,
        overwrite: Annotated[bool, typer.Option(
            "--overwrite", help="Replace a refined model already at OUT.")] = False,
    ) -> None:
        """Bundle-adjust the poses (intrinsics fixed, units kept) into a copy of the project,
        for poses that reproject the sparse points at a pixel or more (SLAM, trackers)."""
        from aacvp_cli.scene.colmap import resolve_project
        from aacvp_cli.scene.refine import REFINE_FROM, refine_model

        paths = resolve_project(project, images, model)
        out = Path(out).expanduser() if out is not None else paths.root / "aacvp" / "refined"
        target = out / "sparse" / "0"
        if target.exists() and not overwrite:
            raise InputError(f"{target} already holds a model; pass --overwrite to replace it.")
        report = refine_model(paths.model_dir, target)
        link = out / "images"
        linked = link.exists() or _link(link, paths.image_dir)
        stdout_console.print(
            f"{report.images} images, {report.points} points: mean reprojection error "
            f"{report.error_before:.3f} -> {report.error_after:.3f} px; camera centres moved "
            f"by a median {report.moved_median:.3g} (at most {report.moved_max:.3g}; the "
            f"cameras span {report.extent:.3g}).", highlight=False)
        if report.error_before < REFINE_FROM:
            stdout_console.print(
                f"[yellow]The poses already reprojected at {report.error_before:.2f} px: "
                "refining well-posed projects gained nothing where it was measured and can "
                "cost accuracy; compare both before you keep it.[/yellow]")
        images_hint = "" if linked else f" --images {paths.image_dir}"
        stdout_console.print(f"Wrote {target}. Next: aacvp reconstruct {out}{images_hint}",
                             highlight=False)


def _link(link: Path, image_dir: Path) -> bool:
    """Point ``link`` at ``image_dir``; False where the file system has no symbolic links."""
    try:
        link.symlink_to(image_dir.resolve(), target_is_directory=True)
    except OSError:
        return False
    return True
