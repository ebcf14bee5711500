"""Write a SimResult in the ASL layout (docs/architecture.md), atomically as a whole directory::

    mav0/imu0/data.csv, sensor.yaml
    mav0/cam0/data.csv, sensor.yaml, tracks.csv, track_landmarks.csv (truth: track -> landmark)
    mav0/cam1/...                               (a rig, camera.cameras > 1: the same, cam0's ids)
    mav0/state_groundtruth_estimate0/data.csv   (17 columns, true velocity and biases)
    mav0/landmarks.csv                          (#id, x, y, z in W)
    mav0/sim.yaml                               (scenario, seed, configuration, version)

A rendered dataset (camera.render) has cam0/data/<ns>.png (.jpg with JPEG) listed in
cam0/data.csv instead of tracks.csv (which only ``camera.render_tracks`` adds), and
mav0/scene.ply, the triangles of the rendered world.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from ... import __version__
from ...config import to_dict
from ...geometry import rot_to_quat_wxyz
from ...io.atomic import atomic_directory
from ...io.sensor_yaml import camera_yaml_text, imu_yaml_text
from ...io.tracks import write_tracks

IMU_HEADER = ("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
              "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]")
GT_HEADER = ("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], "
             "q_RS_y [], q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], "
             "b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], "
             "b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]")


def _write_rows(path: Path, header: str, t_ns: np.ndarray, values: np.ndarray, fmt: str) -> None:
    with open(path, "w", encoding="utf-8", newline="\n") as fh:
        fh.write(header + "\n")
        row = "%d," + ",".join([fmt] * values.shape[1]) + "\n"
        fh.writelines(row % ((int(t),) + tuple(v)) for t, v in zip(t_ns, values))


def _write_camera(result, folder: Path, camera, tracks, index: int, progress: bool) -> None:
    """One camera of the dataset into ``folder`` (camN): sensor.yaml, data.csv and its rendered
    images or its tracks (with cam0's track_landmarks.csv: the truth of every camera's ids)."""
    render = result.config.camera.render
    folder.joinpath("sensor.yaml").write_text(
        camera_yaml_text(camera, comment=f"vigraph simulator ({result.scenario})"))
    if render:
        from .images import render_images
        files = render_images(result, folder / "data", progress, camera_index=index)
    else:
        files = [(int(t), f"{t}.png") for t in tracks.frame_t_ns]  # the camera's own stamps
    with open(folder / "data.csv", "w", encoding="utf-8", newline="\n") as fh:
        fh.write("#timestamp [ns],filename\n")
        fh.writelines(f"{t},{name}\n" for t, name in files)
    if not render or result.config.camera.render_tracks:
        write_tracks(folder / "tracks.csv", tracks)
        if index == 0:
            with open(folder / "track_landmarks.csv", "w", encoding="utf-8", newline="\n") as fh:
                fh.write("#track_id,landmark_id,outlier\n")
                fh.writelines(f"{i},{lm},{int(o)}\n" for i, (lm, o) in
                              enumerate(zip(result.track_landmark, result.track_outlier)))


def write_dataset(result, out: str | Path, overwrite: bool = False, progress: bool = False,
                  inputs=()) -> Path:
    """Write the dataset; returns the folder. The directory appears only when complete; an
    existing one is replaced only with ``overwrite`` and only when it is a previous simulation
    (never one of ``inputs``: vigraph.io.outputs). ``progress``: a bar while rendering."""
    out = Path(out)
    render = result.config.camera.render
    with atomic_directory(out, "simulate", overwrite=overwrite, inputs=inputs) as tmp:
        mav0 = tmp / "mav0"
        for sub in ("imu0", "cam0", "state_groundtruth_estimate0"):
            (mav0 / sub).mkdir(parents=True)
        imu = result.imu
        _write_rows(mav0 / "imu0" / "data.csv", IMU_HEADER, imu.t_ns,
                    np.hstack([imu.gyro, imu.accel]), "%.15g")
        (mav0 / "imu0" / "sensor.yaml").write_text(
            imu_yaml_text(result.imu_noise, comment=f"vigraph simulator ({result.scenario})"))
        _write_camera(result, mav0 / "cam0", result.camera, result.tracks, 0, progress)
        if render:
            from .render import box_surfaces, write_ply
            surf = box_surfaces(result.world, 1, np.random.default_rng(0))
            write_ply(mav0 / "scene.ply", surf.vertices, surf.triangles)
        for k, (camera, tracks) in enumerate(result.rig, 1):
            (mav0 / f"cam{k}").mkdir()
            _write_camera(result, mav0 / f"cam{k}", camera, tracks, k, progress)
        gt = result.ground_truth
        q = rot_to_quat_wxyz(gt.R_W_B)
        _write_rows(mav0 / "state_groundtruth_estimate0" / "data.csv", GT_HEADER, gt.t_ns,
                    np.hstack([gt.p_W, q, gt.v_W, gt.b_g, gt.b_a]), "%.15g")
        with open(mav0 / "landmarks.csv", "w", encoding="utf-8", newline="\n") as fh:
            fh.write("#landmark_id,x [m],y [m],z [m]\n")
            fh.writelines(f"{i},{p[0]:.12g},{p[1]:.12g},{p[2]:.12g}\n"
                          for i, p in enumerate(result.world.landmarks))
        meta = {"generator": f"vigraph {__version__}", "scenario": result.scenario,
                "seed": int(result.seed), "gravity": float(result.gravity),
                "time_offset_s": float(result.time_offset_s),
                "pixel_noise_px": float(result.pixel_noise), "notes": list(result.notes),
                "config": to_dict(result.config)}
        (mav0 / "sim.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    return out
