"""GAC: ground-aware monocular 3D object detection (thesis chapter 2), trained and evaluated.

The whole pipeline of the reference (visualDet3D ``GroundAwareYolo3D``): KITTI-layout data with
calibration-consistent augmentation, 3D anchors with per-bin depth / orientation priors computed on
the training set and ground-filtered, a ResNet backbone with a classification branch and a
Ground-Aware-Convolution regression branch, focal + smooth-L1 losses, decoding, NMS, hill-climbing
orientation post-optimisation, KITTI result files and the official KITTI object protocol.

Commands::

    # the embedded synthetic world (generated and cached on first use), CPU, <= 15 min
    python -m experiments.gac_mono3d --config=experiments/gac_mono3d.py:demo --workdir=runs/gac_demo
    # the paper settings on real KITTI (training/ with image_2, image_3, label_2, calib)
    python -m experiments.gac_mono3d --config=experiments/gac_mono3d.py:kitti \\
        --config.data.root=/data/kitti/object --workdir=runs/gac_kitti

Rerunning the same command resumes from the latest checkpoint in ``workdir/ckpt``. The run ends by
printing the KITTI table and writing ``metrics.json``, KITTI result files in
``predictions/data/`` and figures (3D boxes on validation images, bird's-eye views, GAC offsets).

Presets: ``smoke`` (seconds; tests), ``demo`` (synthetic, CPU minutes), ``bench`` (synthetic,
longer, for the ablations: ``--config.model.neck=plain|disparity``,
``--config.anchors.filter=False``)
and ``kitti`` (paper: crop top 100, 288x1280, right images as extra samples, ResNet-101, Adam 1e-4
cosine to 3e-5 over 30 epochs, batch 8, mirror + photometric augmentation).

Expected results are recorded in ``benchmarks/results/gac_mono3d_demo.json`` (see the README).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import pathlib
import time

import cv2
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from experiments import common
from jaxvision3d import anchors as anchors_lib
from jaxvision3d import viz
from jaxvision3d.data import kitti, synthetic
from jaxvision3d.data import loader as loader_lib
from jaxvision3d.data import transforms as T
from jaxvision3d.eval import kitti_object
from jaxvision3d.losses import detection
from jaxvision3d.models import mono3d, resnet
from jaxvision3d.postprocess import gac_postprocess
from jaxvision3d.train import loop, optimizers
from jaxvision3d.train import state as state_lib

BACKBONES = {
    "tiny": resnet.ResNetTiny,
    "resnet18": resnet.ResNet18,
    "resnet34": resnet.ResNet34,
    "resnet50": resnet.ResNet50,
    "resnet101": resnet.ResNet101,
}
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
DATA_CACHE = pathlib.Path(__file__).resolve().parents[1] / "runs" / "data"
SHARED_KITTI = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_object"


# =================================================================================================
# Config
# =================================================================================================
def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    preset = arg or "demo"
    if preset not in ("smoke", "demo", "bench", "kitti"):
        raise ValueError(f"unknown preset {preset!r}: smoke, demo, bench or kitti")
    c = ml_collections.ConfigDict()
    c.preset = preset
    c.seed = 0

    c.data = ml_collections.ConfigDict()
    c.data.kind = "kitti" if preset == "kitti" else "synthetic"
    c.data.root = ""  # KITTI object folder holding training/; synthetic: generated under cache
    c.data.cache_dir = str(DATA_CACHE)
    c.data.num_frames = {"smoke": 8, "demo": 900, "bench": 3000, "kitti": 0}[preset]
    c.data.val_fraction = 0.2
    c.data.render_size = (160, 512) if preset != "smoke" else (96, 320)
    c.data.camera = "kitti"
    c.data.train_split = ""  # a split file (ids); synthetic: ImageSets/train.txt
    c.data.val_split = ""
    c.data.classes = ("Car",)
    c.data.use_right_image = preset == "kitti"
    c.data.is_reproject = True
    c.data.max_occlusion = 2
    c.data.min_z = 3.0
    c.data.crop_top = 100 if preset == "kitti" else 0
    c.data.input_size = {"smoke": (96, 320), "kitti": (288, 1280)}.get(preset, (160, 512))
    c.data.mirror = preset != "smoke"
    c.data.photometric = preset != "smoke"
    c.data.max_objects = 32
    c.data.batch_size = {"smoke": 2, "demo": 8, "bench": 8, "kitti": 8}[preset]
    c.data.num_workers = 0 if preset == "smoke" else 2

    c.model = ml_collections.ConfigDict()
    c.model.backbone = {"smoke": "tiny", "kitti": "resnet101"}.get(preset, "resnet18")
    c.model.width = {"smoke": 8, "kitti": 64}.get(preset, 32)  # stem width (torchvision: 64)
    c.model.neck = "gac"  # ablations: "plain", "disparity"
    c.model.cls_features = {"smoke": 16, "kitti": 512}.get(preset, 128)
    c.model.reg_features = {"smoke": 16, "kitti": 0}.get(preset, 128)  # 0: backbone width
    c.model.dropout = 0.3
    c.model.pretrained = ""  # torchvision-layout ImageNet weights (.pth with torch, .npz)

    c.anchors = ml_collections.ConfigDict()
    c.anchors.stride = 16
    c.anchors.base_size = 24.0
    c.anchors.ratios = (0.5, 1.0)
    c.anchors.num_scales = 16
    c.anchors.filter = True
    c.anchors.y_range = (-0.5, 1.8)
    c.anchors.x_max = 40.0
    c.anchors.fg_iou = 0.5
    c.anchors.bg_iou = 0.4
    c.anchors.low_quality = False
    c.anchors.orientation = "sin2a_cos2a"
    c.anchors.min_samples = 2 if preset == "smoke" else 10

    c.loss = ml_collections.ConfigDict()
    c.loss.balance_weight = 20.0

    steps = {"smoke": 3, "demo": 800, "bench": 6000, "kitti": 0}[preset]
    c.optim = optimizers.default_config(
        name="adam",
        lr=1e-4 if preset == "kitti" else 5e-4,
        grad_clip_norm=0.1 if preset == "kitti" else 1.0,
        schedule="cosine",
        unit="epochs" if preset == "kitti" else "steps",
        t_max=30 if preset == "kitti" else steps,
        eta_min=3e-5 if preset == "kitti" else 2e-5,
        warmup=0 if preset in ("smoke", "kitti") else 100,
    )
    c.train = ml_collections.ConfigDict()
    c.train.num_steps = steps  # kitti: 0 -> epochs * steps per epoch
    c.train.epochs = 30
    c.train.ckpt_every = {"smoke": 2, "demo": 500, "bench": 2000, "kitti": 2000}[preset]
    c.train.log_every = 1 if preset == "smoke" else 20

    c.eval = ml_collections.ConfigDict()
    # The reference keeps scores > 0.75 (and writes > 0.4); a lower threshold traces the whole
    # precision-recall curve, which is what AP measures.
    c.eval.score_threshold = 0.75 if preset == "kitti" else 0.05
    c.eval.nms_iou = 0.5
    c.eval.max_detections = 50
    c.eval.hill_climb = True
    c.eval.batch_size = 4
    c.eval.num_figures = 2 if preset == "smoke" else 6
    c.eval.figure_score = 0.5  # detections drawn in the figures
    # Also run the trained model on these real KITTI object frames (folder holding training/);
    # skipped when absent. The default is the project's shared sample of four labelled frames.
    c.eval.real_kitti_root = "" if preset == "kitti" else str(SHARED_KITTI)
    return c


# =================================================================================================
# Data
# =================================================================================================
def synthetic_root(cfg) -> pathlib.Path:
    """The cached synthetic dataset for this config (generated on first use)."""
    h, w = cfg.data.render_size
    n, v = cfg.data.num_frames, cfg.data.val_fraction
    key = f"object_{cfg.data.camera}_{h}x{w}_n{n}_v{v}_s{cfg.seed}"
    root = pathlib.Path(cfg.data.cache_dir) / key
    if not (root / "DONE").exists():
        t0 = time.perf_counter()
        rig = synthetic.camera_preset(cfg.data.camera, height=h, width=w)
        synthetic.write_object_dataset(
            root,
            num_frames=cfg.data.num_frames,
            seed=cfg.seed,
            rig=rig,
            val_fraction=cfg.data.val_fraction,
        )
        (root / "DONE").write_text(f"{time.perf_counter() - t0:.1f} s\n")
    return root


def dataset_splits(cfg) -> tuple[pathlib.Path, list[str], list[str]]:
    root = synthetic_root(cfg) if cfg.data.kind == "synthetic" else pathlib.Path(cfg.data.root)
    if not (root / "training").is_dir():
        raise FileNotFoundError(f"{root}: expected a KITTI object folder with training/")
    train_split = cfg.data.train_split or root / "ImageSets" / "train.txt"
    val_split = cfg.data.val_split or root / "ImageSets" / "val.txt"
    return root / "training", kitti.read_split_file(train_split), kitti.read_split_file(val_split)


def make_transforms(cfg, *, train: bool) -> T.Compose:
    h, w = cfg.data.input_size
    steps: list = [T.ConvertToFloat()]
    if train and cfg.data.photometric:
        steps.append(T.PhotometricDistort())
    if cfg.data.crop_top:
        steps.append(T.CropTop(top=cfg.data.crop_top))
    steps.append(T.Resize(h, w))
    if train and cfg.data.mirror:
        steps.append(T.RandomMirror(0.5))
    steps.append(T.Normalize(mean=IMAGENET_MEAN, std=IMAGENET_STD))
    return T.Compose(steps)


def make_dataset(cfg, folder, ids, *, train: bool):
    return loader_lib.KittiObjectDataset(
        folder,
        ids=ids,
        classes=tuple(cfg.data.classes),
        use_right_image=bool(train and cfg.data.use_right_image),
        is_reproject=cfg.data.is_reproject if train else False,
        max_occlusion=cfg.data.max_occlusion if train else None,
        min_z=cfg.data.min_z if train else None,
        skip_empty=False,
    )


BATCH_KEYS = (
    "image",
    "P2",
    "boxes_2d",
    "boxes_3d",
    "alpha",
    "classes",
    "object_mask",
    "batch_mask",
)


def device_batch(batch: dict) -> dict:
    out = {k: np.asarray(batch[k]) for k in BATCH_KEYS}
    out["image"] = out["image"].astype(np.float32)
    out["P2"] = out["P2"].astype(np.float32)
    out["classes"] = out["classes"].astype(np.int32)
    return out


# =================================================================================================
# Anchors and priors
# =================================================================================================
def scales(cfg) -> tuple[float, ...]:
    return tuple(2.0 ** (i / 4.0) for i in range(cfg.anchors.num_scales))


def compute_priors(cfg, dataset, anchors: np.ndarray, cache: pathlib.Path):
    """Per-bin priors over the training set seen through the test transforms (no mirror)."""

    def compute():
        transform = make_transforms(cfg, train=False)
        samples = [transform(dataset[i]) for i in range(len(dataset))]
        batch = loader_lib.collate(samples, max_objects=cfg.data.max_objects, overflow="truncate")
        boxes3d = batch["boxes_3d"]
        return anchors_lib.compute_anchor_priors(
            anchors,
            batch["boxes_2d"],
            boxes3d[..., 2],
            batch["alpha"],
            batch["classes"],
            batch["object_mask"],
            len(cfg.data.classes),
            gt_dims=boxes3d[..., [4, 3, 5]],  # [w, h, l]
            fg_iou=cfg.anchors.fg_iou,
            min_samples=cfg.anchors.min_samples,
            orientation=cfg.anchors.orientation,
            base_size=cfg.anchors.base_size,
            ratios=tuple(cfg.anchors.ratios),
            scales=scales(cfg),
        )

    return anchors_lib.cached_anchor_priors(cache, compute)


# =================================================================================================
# Model, train step, inference
# =================================================================================================
def make_model(cfg) -> mono3d.Mono3DDetector:
    return mono3d.Mono3DDetector(
        num_classes=len(cfg.data.classes),
        num_anchors=len(cfg.anchors.ratios) * cfg.anchors.num_scales,
        backbone=functools.partial(BACKBONES[cfg.model.backbone], width=cfg.model.width),
        cls_features=cfg.model.cls_features,
        reg_features=cfg.model.reg_features or None,
        neck=cfg.model.neck,
        dropout=cfg.model.dropout,
        stride=cfg.anchors.stride,
    )


@dataclasses.dataclass(frozen=True)
class Head:
    """Static per-run arrays of the head: anchors and their prior table."""

    anchors: jax.Array  # (N, 4)
    priors: jax.Array  # (N, C, 6, 2)


def anchor_masks(cfg, head: Head, P2: jax.Array) -> jax.Array:
    """Ground filter per image ``(B, N)`` (all True when disabled)."""
    if not cfg.anchors.filter:
        return jnp.ones((P2.shape[0], head.anchors.shape[0]), bool)
    return jax.vmap(
        lambda P: anchors_lib.anchor_ground_mask(
            head.anchors,
            head.priors,
            P,
            y_range=tuple(cfg.anchors.y_range),
            x_max=cfg.anchors.x_max,
        )
    )(P2)


def make_loss_fn(cfg, model, head: Head):
    def per_image(gt2d, gt3d, alpha, cls, mask, P2, amask):
        return anchors_lib.build_targets(
            head.anchors,
            head.priors,
            gt2d,
            gt3d,
            alpha,
            cls,
            mask,
            P2,
            anchor_mask=amask,
            fg_iou=cfg.anchors.fg_iou,
            bg_iou=cfg.anchors.bg_iou,
            low_quality=cfg.anchors.low_quality,
            orientation=cfg.anchors.orientation,
        )

    def loss_fn(params, batch_stats, batch, key):
        out, updates = model.apply(
            {"params": params, "batch_stats": batch_stats},
            batch["image"],
            batch["P2"],
            train=True,
            rngs={"dropout": key},
            mutable=["batch_stats"],
        )
        amask = anchor_masks(cfg, head, batch["P2"])
        targets = jax.vmap(per_image)(
            batch["boxes_2d"],
            batch["boxes_3d"],
            batch["alpha"],
            batch["classes"],
            batch["object_mask"],
            batch["P2"],
            amask,
        )
        loss, terms = detection.detection_loss(
            out["cls_logits"],
            out["reg"],
            out["facing_logits"],
            targets,
            balance_weights=(cfg.loss.balance_weight,),
            use_facing=cfg.anchors.orientation == "sin2a_cos2a",
            batch_mask=batch["batch_mask"],
        )
        return loss, (terms, updates["batch_stats"])

    return loss_fn


def make_predict_fn(cfg, model, head: Head):
    h, w = cfg.data.input_size

    @jax.jit
    def predict(variables, image, P2):
        out = model.apply(variables, image, P2, train=False)
        amask = anchor_masks(cfg, head, P2)

        def post(cls, reg, facing, P, m):
            return gac_postprocess(
                head.anchors,
                cls,
                reg,
                facing,
                head.priors,
                P,
                anchor_mask=m,
                score_threshold=cfg.eval.score_threshold,
                nms_iou=cfg.eval.nms_iou,
                max_candidates=min(512, int(head.anchors.shape[0])),
                max_detections=cfg.eval.max_detections,
                orientation=cfg.anchors.orientation,
                refine=cfg.eval.hill_climb,
                image_size=(h, w),
            )

        dets = jax.vmap(post)(out["cls_logits"], out["reg"], out["facing_logits"], P2, amask)
        dets["offset"] = out["aux"].get("offset", jnp.zeros(out["reg"].shape[:1]))
        return dets

    return predict


# =================================================================================================
# Evaluation
# =================================================================================================
def to_original_frame(dets: dict, *, crop_top: int, scale: float) -> dict:
    """Map network-image 2D boxes back to the original image (3D boxes are frame-independent)."""
    boxes = np.array(dets["boxes_2d"], np.float64)
    # Resize used the cv2 pixel-centre convention: u_net = (u + 0.5) s - 0.5.
    boxes = (boxes + 0.5) / scale - 0.5
    boxes[:, [1, 3]] += crop_top
    return {**dets, "boxes_2d": boxes}


def evaluate(
    cfg, predict, variables, folder, val_ids, workdir: pathlib.Path, dirs, *, name: str = ""
) -> dict:
    """Predict ``val_ids`` of a KITTI ``training`` folder, write result files, run the protocol.

    ``name`` puts the outputs of a second data set in ``predictions/<name>/``, ``figures/<name>/``
    and ``kitti_eval_<name>.txt``.
    """
    dataset = make_dataset(cfg, folder, val_ids, train=False)
    transform = make_transforms(cfg, train=False)
    pred_dir = dirs["predictions"] / name / "data"
    pred_dir.mkdir(parents=True, exist_ok=True)
    fig_dir = dirs["figures"] / name
    fig_dir.mkdir(parents=True, exist_ok=True)
    names = list(cfg.data.classes)
    bs = cfg.eval.batch_size
    figures = []
    for start in range(0, len(dataset), bs):
        idx = list(range(start, min(start + bs, len(dataset))))
        raw = [dataset[i] for i in idx]
        samples = [transform(s) for s in raw]
        while len(samples) < bs:  # pad the last batch: static shapes, one compile
            samples.append(samples[-1])
        batch = loader_lib.collate(samples, max_objects=cfg.data.max_objects, overflow="truncate")
        dets = jax.device_get(
            predict(
                variables,
                jnp.asarray(batch["image"], jnp.float32),
                jnp.asarray(batch["P2"], jnp.float32),
            )
        )
        for j, sample in enumerate(raw):
            d = {k: np.asarray(v[j]) for k, v in dets.items()}
            keep = d["valid"]
            h0 = sample["image"].shape[0]
            scale = cfg.data.input_size[0] / (h0 - cfg.data.crop_top)
            d = to_original_frame(d, crop_top=cfg.data.crop_top, scale=scale)
            objects = kitti.KittiObjects.from_arrays(
                name=np.array([names[c] for c in d["classes"][keep]], dtype=object),
                truncated=np.full(keep.sum(), -1.0),
                occluded=np.full(keep.sum(), -1),
                alpha=d["alpha"][keep],
                bbox=d["boxes_2d"][keep],
                dimensions=d["boxes_3d"][keep][:, 3:6],
                location=d["boxes_3d"][keep][:, :3],
                rotation_y=d["boxes_3d"][keep][:, 6],
                score=d["scores"][keep],
            )
            kitti.write_label_file(pred_dir / f"{sample['id']}.txt", objects)
            if len(figures) < cfg.eval.num_figures:
                figures.append((sample, d, samples[j], np.asarray(dets["offset"][j])))
    gt = kitti.read_label_folder(folder / "label_2", val_ids)
    preds = kitti.read_label_folder(pred_dir, val_ids, missing="empty")
    classes = tuple(c for c in ("Car", "Pedestrian", "Cyclist") if c in names) or tuple(names)
    text, metrics = kitti_object.get_official_eval_result(gt, preds, classes=classes)
    (workdir / (f"kitti_eval_{name}.txt" if name else "kitti_eval.txt")).write_text(text)
    print(text)
    draw_figures(figures, fig_dir, gt_folder=folder, min_score=cfg.eval.figure_score)
    return metrics


def draw_figures(figures, out: pathlib.Path, *, gt_folder: pathlib.Path, min_score: float) -> None:
    """GT (green) and detections (red) on the image and in a bird's-eye view; GAC offsets."""
    for sample, d, net_sample, offset in figures:
        fid = sample["id"]
        labels = kitti.read_label_file(gt_folder / "label_2" / f"{fid}.txt")
        gt_boxes = labels.boxes3d[labels.name != "DontCare"]
        keep = d["valid"] & (d["scores"] >= min_score)
        image = sample["image"].astype(np.uint8)
        drawn = viz.draw_boxes3d(
            image, sample["P2"], gt_boxes, colors=[(0, 255, 0)] * len(gt_boxes)
        )
        drawn = viz.draw_boxes3d(
            drawn, sample["P2"], d["boxes_3d"][keep], colors=[(255, 64, 64)] * int(keep.sum())
        )
        bev = viz.bev_image(
            None,
            [gt_boxes, d["boxes_3d"][keep]],
            colors=[(0, 160, 0), (220, 40, 40)],
            x_range=(-20, 20),
            z_range=(0, 60),
        )
        bev = cv2.resize(bev, (int(bev.shape[1] * drawn.shape[0] / bev.shape[0]), drawn.shape[0]))
        panel = np.concatenate([drawn, bev], 1)
        cv2.imwrite(str(out / f"{fid}_det.png"), cv2.cvtColor(panel, cv2.COLOR_RGB2BGR))
        if offset.ndim == 2:  # GAC: where each feature cell samples from (feature pixels)
            H, W = net_sample["image"].shape[:2]
            stride = H / offset.shape[0]
            img = np.ascontiguousarray(cv2.resize(image, (W, H)))
            for i in range(0, offset.shape[0], 2):
                for j in range(0, offset.shape[1], 2):
                    u, v = (j + 0.5) * stride, (i + 0.5) * stride
                    end = (int(round(u)), int(round(v + offset[i, j] * stride)))
                    cv2.arrowedLine(
                        img, (int(round(u)), int(round(v))), end, (255, 255, 0), 1, tipLength=0.2
                    )
            cv2.imwrite(str(out / f"{fid}_gac_offsets.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))


# =================================================================================================
# Train and evaluate
# =================================================================================================
def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str) -> dict:
    cfg = config
    wd = pathlib.Path(workdir)
    dirs = common.workdir_layout(wd)
    t_start = time.perf_counter()
    folder, train_ids, val_ids = dataset_splits(cfg)
    train_set = make_dataset(cfg, folder, train_ids, train=True)

    h, w = cfg.data.input_size
    anchors = anchors_lib.generate_anchors(
        (h, w),
        stride=cfg.anchors.stride,
        base_size=cfg.anchors.base_size,
        ratios=tuple(cfg.anchors.ratios),
        scales=scales(cfg),
    )
    prior_key = hashlib.sha1(
        json.dumps(
            [
                str(folder),
                train_ids[:5],
                len(train_ids),
                list(cfg.data.input_size),
                cfg.data.crop_top,
                cfg.anchors.to_dict(),
                list(cfg.data.classes),
            ],
            default=str,
        ).encode()
    ).hexdigest()[:12]
    priors = compute_priors(
        cfg,
        make_dataset(cfg, folder, train_ids, train=False),
        anchors,
        wd / f"anchor_priors_{prior_key}.npz",
    )
    head = Head(jnp.asarray(anchors), jnp.asarray(priors.table(anchors), jnp.float32))

    loader = loader_lib.Loader(
        train_set,
        batch_size=cfg.data.batch_size,
        transform=make_transforms(cfg, train=True),
        seed=cfg.seed,
        shuffle=True,
        drop_last=True,
        max_objects=cfg.data.max_objects,
        overflow="truncate",
        num_workers=cfg.data.num_workers,
    )
    steps_per_epoch = len(loader)
    num_steps = cfg.train.num_steps or cfg.train.epochs * steps_per_epoch

    model = make_model(cfg)
    key = jax.random.key(cfg.seed)
    sample = device_batch(loader.get_batch(0, 0))
    variables = model.init(
        {"params": jax.random.fold_in(key, 1), "dropout": key},
        sample["image"],
        sample["P2"],
        train=False,
    )
    if cfg.model.pretrained:
        variables = resnet.load_pretrained(variables, cfg.model.pretrained, root=("backbone",))
    tx, schedule = optimizers.make_optimizer(cfg.optim, steps_per_epoch=steps_per_epoch)
    state = state_lib.create_train_state(variables, tx)
    step_fn = jax.jit(
        loop.make_train_step(make_loss_fn(cfg, model, head), tx, lr_schedule=schedule),
        donate_argnums=(0,),
    )
    state = common.fit_on_loader(
        cfg,
        state,
        step_fn,
        loader,
        convert=device_batch,
        num_steps=num_steps,
        key=jax.random.fold_in(key, 2),
        workdir=wd,
    )
    loader.close()
    train_s = time.perf_counter() - t_start

    variables = {"params": state.params, "batch_stats": state.batch_stats}
    predict = make_predict_fn(cfg, model, head)
    metrics = evaluate(cfg, predict, variables, folder, val_ids, wd, dirs)
    metrics = {k: float(v) for k, v in metrics.items()}
    real = pathlib.Path(cfg.eval.real_kitti_root) / "training" if cfg.eval.real_kitti_root else None
    if real is not None and (real / "label_2").is_dir():
        # The trained model on real KITTI frames (a domain gap: expect poor numbers).
        ids = sorted(p.stem for p in (real / "label_2").glob("*.txt"))
        real_metrics = evaluate(cfg, predict, variables, real, ids, wd, dirs, name="real_kitti")
        metrics.update({f"real_kitti/{k}": float(v) for k, v in real_metrics.items()})
        metrics["real_kitti/frames"] = len(ids)
    metrics["train/steps"] = int(state.step)
    metrics["train/wall_s"] = train_s
    metrics["wall_s"] = time.perf_counter() - t_start
    common.write_metrics(metrics, wd)
    return metrics


if __name__ == "__main__":
    common.main(__file__, train_and_evaluate)
