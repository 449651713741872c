"""``pvbench render``: render an occluded, pose-labelled dataset in BOP format.

Defaults work with no flag: duck and cat, occlusion 0.4, 100 train and 100
test images of 640x480 (the LINEMOD camera), seed 0, into
``$PVBENCH_WORKSPACE/datasets/<objects>-occ<occlusion>`` (``./workspace`` by
default). Every object is in every image unless ``--one-per-image``: one
render then labels several targets (as in Occlusion-LINEMOD, where each image
annotates all objects), and each target's occluders are placed so as not to
touch the others.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pvbench.commands import parse_range
from pvbench.errors import PvbenchError


def _models_spec(path: Path | None) -> str | None:
    """The --models value as the config records it: a bundled set's name, or the folder's absolute path."""
    from pvbench.assets import BUNDLED_SETS

    if path is None:
        return None
    if str(path) in BUNDLED_SETS and not path.exists():
        return str(path)
    return str(path.resolve())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pvbench.render.scenes import SCENES  # cheap: the scenes' modules load when one is built

    parser.description = __doc__.split("\n\n")[0].split(": ", 1)[1] if __doc__ else None
    p = parser
    p.add_argument("--objects", default="duck,cat", help="target objects, comma-separated (duck,cat)")
    p.add_argument("--occlusion", default="0.4", help="fraction of each target hidden: 0.4, or a range 0.2:0.6 (0.4)")
    p.add_argument("--count", type=int, default=None, help="images per split (100; with --protocol: the protocol's own, 60)")
    p.add_argument("--split", default="train,test", help="splits to render: train, test or train,test (both)")
    p.add_argument("--out", type=Path, help="output folder (default: $PVBENCH_WORKSPACE/datasets/<objects>-occ<occ>)")
    p.add_argument("--seed", type=int, default=0, help="dataset seed (0)")
    p.add_argument("--size", default="640x480", help="image size WxH; K is LINEMOD's scaled to it (640x480)")
    p.add_argument("--camera", help="intrinsics fx,fy,cx,cy for the image size (default: LINEMOD's)")
    p.add_argument("--workers", type=int, default=1, help="rendering processes (1); with --executor ray and no "
                   "--ray-address, the CPUs of the local Ray instance")
    p.add_argument("--executor", default="local", choices=["local", "ray"],
                   help="local: worker processes (default); ray: one Ray task per image (the ray extra)")
    p.add_argument("--ray-address", metavar="ADDR", help="join this Ray cluster (HOST:PORT, ray://HOST:PORT, auto); "
                   "default: start a local instance")
    p.add_argument("--ray-files", default="auto", choices=["auto", "driver", "shared"],
                   help="driver: tasks return the image files and this process writes them (no shared filesystem "
                        "needed); shared: tasks write into --out, which every node must see; auto (default): "
                        "shared on a local Ray instance, driver with --ray-address")
    p.add_argument("--backend", default="auto", choices=["auto", "egl", "osmesa"], help="OpenGL backend (auto: EGL, else OSMesa)")
    p.add_argument("--one-per-image", action="store_true", help="one target per image, cycling through --objects")
    p.add_argument("--occluders", default="objects,primitives,patches", help="occluder kinds to draw from")
    p.add_argument("--occluders-per-target", default="1:2", help="occluders per occluded target, N or MIN:MAX (1:2)")
    p.add_argument("--distance", default="0.5:1.0", help="target distance range in metres (0.5:1.0)")
    p.add_argument("--views", default="upper", choices=["upper", "sphere"], help="view directions: the upper hemisphere or the whole sphere")
    p.add_argument("--inplane", type=float, default=None, metavar="DEG",
                   help="in-plane rotation drawn from +-DEG degrees (45, LINEMOD-like; 180: any)")
    p.add_argument("--backgrounds", type=Path, help="folder of background images (default: procedural textures)")
    p.add_argument("--models", type=Path, help="a BOP models folder, or a bundled set: linemod (the stand-ins, default) or dock (the robot's recovery module)")
    p.add_argument("--scene", default="object", choices=SCENES.names(), help="scene kind (object)")
    p.add_argument("--env", default="land", choices=["land", "surface", "underwater"], help="robot scene environment (land)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset rendered with another config")
    p.add_argument("--preview", type=Path, metavar="PNG", help="also write a contact sheet of a few samples")
    p.add_argument("--antialias", default="msaa", choices=["msaa", "edges", "none"],
                   help="msaa: 4x multisampled colour (default); edges: one pass, depth-step pixels softened "
                        "(faster; colour may differ by one level in rare pixels between runs); none")
    p.add_argument("--truncation", type=float, default=0.0, metavar="SHARE",
                   help="largest share of a target's silhouette that may lie outside the image (0: none); "
                        "the pixels beyond the border count towards its occlusion, as in BOP, so --occlusion's "
                        "maximum bounds the truncation too")
    p.add_argument("--randomise", action="store_true",
                   help="every randomisation on (object scene), BlenderProc-like: " + randomise_help()
                        + "; any of those flags given as well overrides its part")
    p.add_argument("--layout", default="floating", choices=["floating", "tabletop"],
                   help="floating: objects in the air before a background (default); tabletop: targets, "
                        "distractors and occluders dropped onto a textured plane with MuJoCo physics, cameras on "
                        "a shell around them (object scene)")
    p.add_argument("--views-per-scene", type=int, default=None, metavar="N",
                   help="tabletop layout: images per dropped scene, each from its own camera with its own "
                        "occluder slides (25, as BOP's BlenderProc images; 1: a drop per image)")
    p.add_argument("--distractor-count", default=None, metavar="N|MIN:MAX",
                   help="unlabelled objects per image (object scene): other objects of the set, tinted primitives "
                        "and --distractors meshes, each clear of every target (0; tabletop or --randomise: 3:6)")
    p.add_argument("--distractors", type=Path, metavar="DIR",
                   help="a folder of your own meshes (PLY, OBJ, STL, ...) to add to the distractors")
    p.add_argument("--effects", default=None, metavar="LIST",
                   help="camera effects after the labels: all, none (default) or some of defocus, motion, exposure, "
                        "noise, white-balance, jpeg; each applied to half of the images, strengths drawn per image")
    p.add_argument("--lights", default=None, metavar="N|MIN:MAX",
                   help=f"lights per image, at most {MAX_LIGHTS} (1:3; object scene)")
    p.add_argument("--light-kinds", default=None, metavar="LIST",
                   help="kinds each light is drawn from: directional (default), point, spot, or all; point and spot "
                        "lights sit 0.4-1.5 m from a target on the camera's side (object scene)")
    p.add_argument("--shadows", action=argparse.BooleanOptionalAction, default=None,
                   help="directional and spot lights cast shadows (shadow maps; point lights cast none)")
    p.add_argument("--backdrop", action=argparse.BooleanOptionalAction, default=None,
                   help="floating layout: a textured wall 0.05-0.5 m behind the objects, facing the camera within "
                        "35 degrees, lit and shadowed like them and in the depth image (a --textures set, or "
                        "procedural ones); the background shows beyond it")
    p.add_argument("--ambient", default=None, choices=["flat", "environment"],
                   help="flat: grey ambient light (default); environment: tinted by the background's mean colour")
    p.add_argument("--materials", default=None, metavar="SPEC",
                   help="fixed: each mesh's own material (default); random: metallic 0:0.5 and roughness 0.05:1 per "
                        "object and image; or ranges, e.g. metallic=0:0.3,roughness=0.2:1")
    p.add_argument("--textures", metavar="procedural|DIR|none",
                   help="surfaces of the primitives and patches: procedural (wood, stone, fabric, tiles with "
                        "roughness and normal maps), a folder of your own texture sets, or none: vertex-colour "
                        "patterns (the default)")
    p.add_argument("--no-check", action="store_true", help="skip the dataset check at the end")
    p.add_argument("--protocol", metavar="NAME",
                   help="render a benchmark protocol's test set of each of --objects instead (lm, lmo, occ-mixed, "
                        "robot-land, ...): the images `pvbench evaluate` scores, into the workspace's "
                        "protocols/NAME/OBJECT (or --out, for one object); the protocol fixes the scene, so only "
                        f"{', '.join('--' + o.replace('_', '-') for o in PROTOCOL_OPTIONS)} go with it")


#: the options that go with ``--protocol`` (every other one is the protocol's to set)
PROTOCOL_OPTIONS = ("objects", "count", "split", "out", "workers", "backend", "overwrite", "preview", "no_check")


#: ``--lights`` maximum (pyrender's shader takes four lights of each kind)
MAX_LIGHTS = 4
#: ``--materials random``
RANDOM_MATERIALS = {"metallic": (0.0, 0.5), "roughness": (0.05, 1.0)}


def parse_materials(text: str) -> dict[str, tuple[float, float] | None]:
    """``--materials`` as ``{"metallic": range or None, "roughness": range or None}``."""
    out: dict[str, tuple[float, float] | None] = {"metallic": None, "roughness": None}
    text = str(text).strip()
    if text == "fixed":
        return out
    if text == "random":
        return {**out, **RANDOM_MATERIALS}
    for item in text.split(","):
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or key not in out:
            raise PvbenchError(f"--materials '{text}': expected fixed, random, or metallic=MIN:MAX and/or "
                               f"roughness=MIN:MAX (comma-separated), got '{item}'")
        lo, hi = parse_range(value, f"materials {key}")
        if not 0.0 <= lo <= hi <= 1.0:
            raise PvbenchError(f"--materials {key}={value}: expected a range within [0, 1]")
        out[key] = (lo, hi)
    return out


def parse_light_kinds(text: str) -> tuple[str, ...]:
    """``--light-kinds`` as a tuple of :data:`~pvbench.render.engine.LIGHT_KINDS` (in their order)."""
    from pvbench.render.engine import LIGHT_KINDS

    names = [n.strip() for n in str(text).split(",") if n.strip()]
    if names == ["all"]:
        return LIGHT_KINDS
    bad = [n for n in names if n not in LIGHT_KINDS]
    if bad or not names:
        raise PvbenchError(f"--light-kinds '{text}': expected all or some of {', '.join(LIGHT_KINDS)}")
    return tuple(k for k in LIGHT_KINDS if k in names)


#: ``--randomise``: every randomisation on, as the flags' values (``pvbench bench render --randomise``
#: renders the same); a flag given beside it keeps its own value.
RANDOMISE = {"lights": "1:4", "light_kinds": "all", "shadows": True, "ambient": "environment",
             "materials": "random", "textures": "procedural", "effects": "all", "backdrop": True,
             "distractor_count": "3:6"}
#: The flags' own defaults, without ``--randomise``.
PLAIN = {"lights": "1:3", "light_kinds": "directional", "shadows": False, "ambient": "flat", "materials": "fixed",
         "textures": None, "effects": "none", "backdrop": False}


def randomise_help() -> str:
    return " ".join(f"--{k.replace('_', '-')}" + ("" if v is True else f" {v}") for k, v in RANDOMISE.items())


def apply_presets(args: argparse.Namespace) -> None:
    """Fill the flags not given: from :data:`RANDOMISE` with ``--randomise``, else their defaults."""
    randomise = getattr(args, "randomise", False)
    if randomise and args.scene != "object":
        raise PvbenchError("--randomise: the object scene's randomisations; the robot scene lights its "
                           "environment itself")
    if getattr(args, "backdrop", None) is None and getattr(args, "layout", "floating") != "floating":
        args.backdrop = False  # the wall is the floating layout's; the tabletop has its table
    for key, plain in PLAIN.items():
        if getattr(args, key, None) is None:
            setattr(args, key, RANDOMISE[key] if randomise else plain)
    if args.distractor_count is None and randomise:
        args.distractor_count = RANDOMISE["distractor_count"]


def build_config(args: argparse.Namespace):
    """A :class:`~pvbench.render.config.RenderConfig` from the parsed flags."""
    from pvbench.geometry.camera import LINEMOD_CAMERA, parse_intrinsics, parse_size
    from pvbench.occluders import parse_kinds, parse_occlusion
    from pvbench.render.config import RenderConfig
    from pvbench.render.effects import parse_effects

    apply_presets(args)
    w, h = parse_size(args.size)
    if args.camera:
        camera = parse_intrinsics(args.camera, w, h)
    else:
        camera = LINEMOD_CAMERA if (w, h) == (640, 480) else LINEMOD_CAMERA.resized(w, h)
    problems = camera.validate()
    if problems:
        raise PvbenchError(f"--camera/--size: {'; '.join(problems)}")
    distance = parse_range(args.distance, "distance")
    if distance[0] <= 0.05:
        raise PvbenchError(f"--distance '{args.distance}': targets must be more than 0.05 m away")
    inplane = {}
    if args.inplane is not None:
        if not 0 <= args.inplane <= 180:
            raise PvbenchError(f"--inplane {args.inplane:g}: expected degrees in [0, 180]")
        inplane["max_inplane_deg"] = float(args.inplane)
    if not 0.0 <= args.truncation < 1.0:
        raise PvbenchError(f"--truncation {args.truncation:g}: expected a share of the silhouette in [0, 1)")
    if args.distractor_count is None:
        args.distractor_count = "3:6" if args.layout == "tabletop" and args.scene == "object" else "0"
    n_dis = parse_range(args.distractor_count, "distractor-count", int)
    if n_dis[0] < 0:
        raise PvbenchError(f"--distractor-count '{args.distractor_count}': expected counts >= 0")
    if args.distractors is not None and n_dis[1] == 0:
        raise PvbenchError("--distractors DIR adds meshes to the distractors; say how many per image with "
                           "--distractor-count N or MIN:MAX")
    if n_dis[1] > 0 and args.scene != "object":
        raise PvbenchError("--distractor-count applies to the object scene; the robot scene has its environment's props")
    n_lights = parse_range(args.lights, "lights", int)
    if n_lights[0] < 0 or n_lights[1] > MAX_LIGHTS:
        raise PvbenchError(f"--lights '{args.lights}': expected counts in 0..{MAX_LIGHTS}")
    light_kinds = parse_light_kinds(args.light_kinds)
    materials = parse_materials(args.materials)
    if args.layout == "tabletop":
        kinds = parse_kinds(args.occluders)
        if not set(kinds) & {"objects", "primitives"}:
            raise PvbenchError(f"--occluders {args.occluders}: the tabletop layout's occluders stand on the table; "
                               "give objects and/or primitives (patches are the floating layout's)")
    if args.backdrop and args.layout != "floating":
        raise PvbenchError("--backdrop: the floating layout's wall behind the objects; the tabletop layout has "
                           "its table")
    views_per_scene = getattr(args, "views_per_scene", None)
    if views_per_scene is None:
        from pvbench.render.tabletop import VIEWS_PER_SCENE

        views_per_scene = VIEWS_PER_SCENE if args.layout == "tabletop" else 1
    elif views_per_scene < 1 or (views_per_scene > 1 and args.layout != "tabletop"):
        raise PvbenchError(f"--views-per-scene {views_per_scene}: expected a count >= 1, and more than 1 only "
                           "with --layout tabletop (a floating image is a scene of its own)")
    textures = None if args.textures == "none" else args.textures
    if textures is not None and textures != "procedural":
        textures = str(Path(textures).resolve())
    lighting = {"lights": n_lights, "light_kinds": light_kinds, "shadows": bool(args.shadows),
                "ambient": args.ambient, "textures": textures, "layout": args.layout, "backdrop": bool(args.backdrop),
                "views_per_scene": views_per_scene, **materials}
    if args.scene != "object":
        changed = [flag for flag, on in (("--lights", n_lights != (1, 3)), ("--light-kinds", light_kinds != ("directional",)),
                                         ("--shadows", args.shadows), ("--ambient", args.ambient != "flat"),
                                         ("--materials", any(v is not None for v in materials.values())),
                                         ("--textures", textures is not None), ("--backdrop", args.backdrop),
                                         ("--layout", args.layout != "floating")) if on]
        if changed:
            raise PvbenchError(f"{', '.join(changed)}: the object scene's lighting and materials; the robot scene "
                               "lights its environment itself")
    n_occ = parse_range(args.occluders_per_target, "occluders-per-target", int)
    if n_occ[0] < 1:
        raise PvbenchError("--occluders-per-target: at least 1")
    return RenderConfig(
        objects=tuple(n.strip().lower() for n in args.objects.split(",") if n.strip()),
        occlusion=parse_occlusion(args.occlusion),
        occluder_kinds=parse_kinds(args.occluders),
        occluders_per_target=n_occ,
        one_per_image=args.one_per_image,
        camera=camera,
        distance=distance,
        views=args.views,
        backgrounds=str(args.backgrounds.resolve()) if args.backgrounds else None,
        seed=args.seed,
        scene=args.scene,
        env=args.env if args.scene == "robot" else "land",
        models=_models_spec(args.models),
        antialias=args.antialias,
        truncation=float(args.truncation),
        effects=parse_effects(args.effects),
        distractors=n_dis,
        distractor_dir=str(args.distractors.resolve()) if args.distractors else None,
        **lighting,
        **inplane,
    )


def run(args: argparse.Namespace) -> int:
    from pvbench.render.backgrounds import make_backgrounds
    from pvbench.render.generate import RenderJob
    from pvbench.render.generate import run as run_job
    from pvbench.workspace import dataset_dir

    if args.protocol:
        return _run_protocol(args)
    if args.count is None:
        args.count = 100
    cfg = build_config(args)
    if args.backgrounds:
        make_backgrounds(args.backgrounds)  # a folder without images fails here, before anything is written
    if cfg.textures not in (None, "procedural"):
        from pvbench.render.textures import load_texture_folder

        load_texture_folder(cfg.textures)  # a folder without a material fails here, before anything is written
    if args.distractors:
        from pvbench.render.object_scene import load_distractors

        load_distractors(cfg.distractor_dir)  # likewise an empty folder or an unreadable mesh
    splits = [s.strip() for s in args.split.split(",") if s.strip()]
    if args.count < 1:
        raise PvbenchError(f"--count must be >= 1, got {args.count}")
    out = args.out or dataset_dir(f"{'-'.join(cfg.objects)}-occ{cfg.occlusion}")
    if args.executor != "ray" and (args.ray_address or args.ray_files != "auto"):
        raise PvbenchError("--ray-address and --ray-files apply to --executor ray")
    job = RenderJob(cfg, out, {s: args.count for s in splits}, args.workers, args.backend, args.overwrite,
                    executor=args.executor, ray_address=args.ray_address, ray_files=args.ray_files)
    summary = run_job(job)
    info = summary.renderer
    print(f"renderer: {info.get('backend')} ({info.get('gl_vendor')}, {info.get('gl_renderer')})")
    for split in splits:
        print(f"{split}: {summary.rendered[split]} rendered, {summary.existing[split]} already there")
    total = sum(summary.rendered.values())
    if total:
        print(f"{total} images in {summary.seconds:.1f}s ({total / summary.seconds:.1f} img/s) -> {out}")
    else:
        print(f"nothing to do: {out} is complete")
    return _check_and_preview(args, out, splits, cfg.scene, cfg.camera.width)


def _run_protocol(args: argparse.Namespace) -> int:
    """``--protocol NAME``: each object's test set under a registered protocol, as ``evaluate`` renders it."""
    from pvbench.benchmark.protocols import PROTOCOLS, get_protocol
    from pvbench.objects import LINEMOD_IDS

    defaults = argparse.ArgumentParser()
    add_arguments(defaults)
    given = [k for k, v in vars(defaults.parse_args([])).items()
             if k not in PROTOCOL_OPTIONS and k != "protocol" and getattr(args, k, v) != v]
    if given:
        raise PvbenchError(f"--protocol {args.protocol} fixes the scene; drop "
                           f"{', '.join('--' + k.replace('_', '-') for k in given)} (with --protocol only "
                           f"{', '.join('--' + o.replace('_', '-') for o in PROTOCOL_OPTIONS)} apply)")
    if args.protocol not in PROTOCOLS:
        raise PvbenchError(f"--protocol '{args.protocol}': no such protocol; known: {', '.join(PROTOCOLS.names())}")
    protocol = get_protocol(args.protocol)
    if protocol.is_real:
        raise PvbenchError(f"--protocol {protocol.name} is real BOP data in {protocol.bop_dir}; there is nothing to render")
    if args.split not in (defaults.get_default("split"), "test"):
        raise PvbenchError(f"--split '{args.split}': a protocol has a test split only (--split test)")
    if args.count is not None and args.count < 1:
        raise PvbenchError(f"--count must be >= 1, got {args.count}")
    objects = [o.strip() for o in args.objects.split(",") if o.strip()]
    if not objects:
        raise PvbenchError("--objects: no object named")
    for obj in objects:
        protocol.check_object(obj)  # names the protocol's objects (LINEMOD's, each with its id)
    if args.out is not None and len(objects) > 1:
        raise PvbenchError(f"--out {args.out} holds one object's test set; name one object, or leave --out out "
                           f"(each goes to the workspace's protocols/{protocol.name}/OBJECT)")
    if args.preview is not None and len(objects) > 1:
        raise PvbenchError(f"--preview {args.preview} shows one object's test set; name one object")
    ok = True
    for obj in objects:
        out = protocol.render_test_set(obj, LINEMOD_IDS[obj], args.count, out=args.out, workers=args.workers,
                                       backend=args.backend, rerender=args.overwrite)
        print(f"{protocol.name}/{obj}: {args.count or protocol.count} test images -> {out}")
        width = protocol.render_config(obj, LINEMOD_IDS[obj]).camera.width
        ok &= _check_and_preview(args, out, ["test"], protocol.scene, width) == 0
    return 0 if ok else 1


def _check_and_preview(args: argparse.Namespace, out: Path, splits: list[str], scene: str, width: int) -> int:
    """The dataset check (unless --no-check) and the preview sheet (--preview); 0 when the check passed."""
    from pvbench.dataset.check import CheckConfig, check_dataset

    ok = True
    if not args.no_check:
        for split in splits:
            cfg_check = CheckConfig(max_images=200)
            report = check_dataset(out, split, cfg_check)
            print(report.summary(max_lines=10))
            ok &= report.ok
    if args.preview:
        from pvbench.render.preview import contact_sheet

        if scene == "robot":  # one annotated frame, full size
            contact_sheet(out, splits[0], args.preview, count=1, columns=1, tile_width=width)
        else:
            contact_sheet(out, splits[0], args.preview)
        print(f"preview: {args.preview}")
    return 0 if ok else 1
