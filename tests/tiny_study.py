"""A tiny TLIVS study for the mission tests: studies/tlivs_quick.yaml's stage 1 and materials,
a walled 0.2 m x 0.1 m deck section and a few dozen spheres dropped over its inclined part, so that
within 0.1 s some CCF pass the apertures and some particles roll over the discharge end."""

from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def tiny_config(**dem):
    cfg = yaml.safe_load((ROOT / "studies" / "tlivs_quick.yaml").read_text())
    cfg["materials_file"] = str(ROOT / "studies" / "materials" / "ginseng_ccf.yaml")
    for key in ("until", "drive_start", "drive_ramp"):   # the study's; a test asks for its own
        cfg["dem"].pop(key, None)
    cfg["dem"].update({"duration": 0.15, "output_interval": 0.01, "check_interval": 0.001,
                       "checkpoint_interval": 0.05, "threads": 1, **dem})
    cfg.pop("report", None)
    cfg.pop("seeds", None)   # one charge (feed.seed) unless a test asks for more
    cfg["deck"].update({"length": 0.2, "width": 0.1, "bent": {"feed_length": 0.0, "discharge_length": 0.02},
                        "periodic_width": False, "side_walls": True,
                        "end_walls": "none", "stack": [{"offset": [0, 0, -0.05], "apertures": None}]})
    cfg["feed"] = {"box_min": [-0.045, -0.07, 0.02], "box_max": [0.045, 0.085, 0.06], "seed": 3,
                   "velocity": [0.0, 0.3, 0.0],
                   "species": [{"name": "ginseng", "material": "ginseng", "count": 4,
                                "diameter": {"mean": 0.016, "std": 0.002, "min": 0.012, "max": 0.02}},
                               {"name": "ccf", "material": "ccf", "count": 40,
                                "diameter": {"mean": 0.003, "std": 0.0002, "min": 0.0026, "max": 0.0034}}]}
    cfg["runs"] = ["z", "coupled"]
    return cfg


def write_tiny(folder, **dem) -> Path:
    path = Path(folder) / "tiny.yaml"
    path.write_text(yaml.safe_dump(tiny_config(**dem), sort_keys=False))
    return path


def shaped_config(**dem):
    """The tiny study with ginseng as tapered-root clumps in 3 size classes and, beside the CCF
    spheres, CCF as 3-sphere bonded fibres, fed at 0.1 kg/s in batches every 0.02 s."""
    cfg = tiny_config(**dem)
    cfg["feed"]["species"][0] = {"name": "ginseng", "material": "ginseng", "count": 6, "classes": 3,
                                 "length": {"mean": 0.03, "std": 0.004, "min": 0.024, "max": 0.036},
                                 "shape": {"kind": "root", "head_radius": 0.006, "tip_radius": 0.0025}}
    cfg["feed"]["species"].append({"name": "fibre", "material": "ccf", "count": 8,
                                   "length": {"mean": 0.009, "std": 0.0}, "classes": 1,
                                   # a soft bond keeps the fibre's critical step above dem.time_step
                                   "shape": {"kind": "fibre", "diameter": 0.003, "segments": 3,
                                             "youngs_modulus": 3.0e5}})
    cfg["feed"].update(rate=0.1, interval=0.02)
    return cfg


def run_dem_but_z_fails(folder, study, run, *args, **kwargs):
    """`pipeline.study.run_dem`, except that the run z raises (a job function for failure tests)."""
    if run == "z":
        raise RuntimeError("z broke")
    return _RUN_DEM(folder, study, run, *args, **kwargs)


from pipeline.study import run_dem as _RUN_DEM  # noqa: E402  (the real one, before any monkeypatch)
