"""Tests of jaxvision3d.models.resnet: shapes, init, BatchNorm modes, frozen masks, weight import.

The torchvision key/shape layout is generated here from the published architecture (He et al.
2016; torchvision ``resnet.py``: ResNet v1.5, stride on the Bottleneck's 3x3 conv), independently
of the library's Flax-to-torchvision naming. With PyTorch installed, a small ResNet written with
``torch.nn`` only is fed the same torchvision-layout weights and must agree with the Flax model.
"""

from __future__ import annotations

import functools
import math

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvision3d.errors import Jaxvision3dError
from jaxvision3d.models import resnet as R

_ARCH = {
    18: ("basic", (2, 2, 2, 2)),
    34: ("basic", (3, 4, 6, 3)),
    50: ("bottleneck", (3, 4, 6, 3)),
    101: ("bottleneck", (3, 4, 23, 3)),
}


def torchvision_shapes(
    kind: str, blocks, *, width: int = 64, num_classes: int = 1000
) -> dict[str, tuple]:
    """{key: shape} of a torchvision ResNet state dict, fc and num_batches_tracked included."""
    shapes: dict[str, tuple] = {}

    def bn(prefix, c):
        for leaf in ("weight", "bias", "running_mean", "running_var"):
            shapes[f"{prefix}.{leaf}"] = (c,)
        shapes[f"{prefix}.num_batches_tracked"] = ()

    shapes["conv1.weight"] = (width, 3, 7, 7)
    bn("bn1", width)
    inplanes = width
    for i, n in enumerate(blocks):
        planes = width * 2**i
        for j in range(n):
            p = f"layer{i + 1}.{j}"
            stride = 2 if (i > 0 and j == 0) else 1
            if kind == "basic":
                shapes[f"{p}.conv1.weight"] = (planes, inplanes, 3, 3)
                bn(f"{p}.bn1", planes)
                shapes[f"{p}.conv2.weight"] = (planes, planes, 3, 3)
                bn(f"{p}.bn2", planes)
                out = planes
            else:
                shapes[f"{p}.conv1.weight"] = (planes, inplanes, 1, 1)
                bn(f"{p}.bn1", planes)
                shapes[f"{p}.conv2.weight"] = (planes, planes, 3, 3)
                bn(f"{p}.bn2", planes)
                shapes[f"{p}.conv3.weight"] = (planes * 4, planes, 1, 1)
                bn(f"{p}.bn3", planes * 4)
                out = planes * 4
            if j == 0 and (stride != 1 or inplanes != out):
                shapes[f"{p}.downsample.0.weight"] = (out, inplanes, 1, 1)
                bn(f"{p}.downsample.1", out)
            inplanes = out
    shapes["fc.weight"] = (num_classes, inplanes)
    shapes["fc.bias"] = (num_classes,)
    return shapes


def random_state_dict(shapes: dict[str, tuple], seed: int = 0) -> dict[str, np.ndarray]:
    """Plausible random weights: He-normal convs, BN scale/var in [0.5, 1.5]."""
    rng = np.random.default_rng(seed)
    sd = {}
    for k, shape in shapes.items():
        if k.endswith("num_batches_tracked"):
            sd[k] = np.array(7, dtype=np.int64)
        elif len(shape) == 4:
            fan_out = shape[0] * shape[2] * shape[3]
            sd[k] = rng.normal(0.0, math.sqrt(2.0 / fan_out), shape).astype(np.float32)
        elif k.endswith(("running_var",)) or (k.endswith(".weight") and len(shape) == 1):
            sd[k] = rng.uniform(0.5, 1.5, shape).astype(np.float32)
        else:
            sd[k] = rng.normal(0.0, 0.1, shape).astype(np.float32)
    return sd


def flax_location(key: str) -> tuple[str, tuple[str, ...], bool]:
    """Independent inverse naming: torchvision key -> (collection, Flax path, is_conv_kernel)."""
    parts = key.split(".")
    path: list[str] = []
    i = 0
    while i < len(parts) - 1:
        p = parts[i]
        if p.startswith("layer"):
            path.append(f"{p}_{parts[i + 1]}")
            i += 2
        elif p == "downsample":
            path.append({"0": "downsample_conv", "1": "downsample_bn"}[parts[i + 1]])
            i += 2
        else:
            path.append(p)
            i += 1
    leaf = parts[-1]
    is_conv = path[-1].startswith("conv") or path[-1] == "downsample_conv"
    if leaf == "weight":
        return "params", (*path, "kernel" if is_conv else "scale"), is_conv
    if leaf == "bias":
        return "params", (*path, "bias"), False
    return "batch_stats", (*path, {"running_mean": "mean", "running_var": "var"}[leaf]), False


def export_torchvision(variables, shapes: dict[str, tuple]) -> dict[str, np.ndarray]:
    """Flax variables -> torchvision-layout dict for the keys of ``shapes`` (HWIO -> OIHW)."""
    sd = {}
    for key in shapes:
        if key.startswith("fc.") or key.endswith("num_batches_tracked"):
            continue
        collection, path, is_conv = flax_location(key)
        leaf = variables[collection]
        for p in path:
            leaf = leaf[p]
        leaf = np.asarray(leaf)
        sd[key] = leaf.transpose(3, 2, 0, 1) if is_conv else leaf
    return sd


def abstract_variables(model, hw=(32, 32)):
    x = jnp.zeros((1, *hw, 3), jnp.float32)
    return jax.eval_shape(functools.partial(model.init, train=False), jax.random.key(0), x)


def _leaves_with_paths(tree):
    return flax.traverse_util.flatten_dict(tree)


# ----------------------------------------------------------------------------------- shapes


@pytest.mark.parametrize(
    "ctor", [R.ResNetTiny, R.ResNetTinyBottleneck], ids=["basic", "bottleneck"]
)
@pytest.mark.parametrize("output_stride,num_stages", [(32, 4), (16, 4), (8, 4), (32, 3), (16, 2)])
def test_feature_shapes(ctor, output_stride, num_stages):
    model = ctor(output_stride=output_stride, num_stages=num_stages)
    h, w = 37, 50
    x = jnp.zeros((2, h, w, 3))
    variables = abstract_variables(model, (h, w))
    out = jax.eval_shape(lambda v: model.apply(v, x, train=False), variables)
    strides = R.feature_strides(num_stages=num_stages, output_stride=output_stride)
    chans = R.feature_channels(model)
    assert set(out) == set(R.FEATURE_NAMES[: num_stages + 1]) == set(strides) == set(chans)
    for name, feat in out.items():
        # Every stride-2 op rounds up like PyTorch's (k=3, p=1) / (k=7, p=3) / (k=1, p=0).
        hh, ww = h, w
        for _ in range(int(math.log2(strides[name]))):
            hh, ww = (hh + 1) // 2, (ww + 1) // 2
        assert feat.shape == (2, hh, ww, chans[name]), name
    assert max(strides.values()) == min(output_stride, 2 ** (num_stages + 1))


def test_gac_backbone_is_stride16_1024():
    model = R.ResNet101(num_stages=3)
    out = jax.eval_shape(
        lambda v: model.apply(v, jnp.zeros((1, 288, 1280, 3)), train=False),
        abstract_variables(model, (288, 1280)),
    )
    assert out["layer3"].shape == (1, 18, 80, 1024)
    assert "layer4" not in out


def test_bad_configuration_raises():
    with pytest.raises(Jaxvision3dError, match="output_stride"):
        R.feature_strides(output_stride=4)
    with pytest.raises(Jaxvision3dError, match="num_stages"):
        abstract_variables(R.ResNetTiny(num_stages=5))
    with pytest.raises(Jaxvision3dError, match=r"\(B, H, W, C\)"):
        R.ResNetTiny().init(jax.random.key(0), jnp.zeros((32, 32, 3)), train=False)


# ----------------------------------------------------------------------------------- init, BN


def test_conv_init_is_untruncated_he_fan_out():
    variables = R.ResNetTiny().init(jax.random.key(1), jnp.zeros((1, 32, 32, 3)), train=False)
    k = np.asarray(variables["params"]["layer4_0"]["conv2"]["kernel"])  # (3, 3, 64, 64)
    expected = math.sqrt(2.0 / (3 * 3 * 64))
    assert abs(k.std() / expected - 1) < 0.03
    assert abs(k.mean()) < 0.03 * expected
    assert np.abs(k).max() > 3.5 * expected  # a truncated normal (Flax he_normal) stops at 2 std
    bn = variables["params"]["layer4_0"]["bn2"]
    np.testing.assert_array_equal(bn["scale"], 1.0)
    np.testing.assert_array_equal(bn["bias"], 0.0)
    np.testing.assert_array_equal(variables["batch_stats"]["bn1"]["var"], 1.0)
    zero = R.ResNetTiny(zero_init_residual=True).init(
        jax.random.key(1), jnp.zeros((1, 32, 32, 3)), train=False
    )
    np.testing.assert_array_equal(zero["params"]["layer4_0"]["bn2"]["scale"], 0.0)


def test_batchnorm_train_eval_and_frozen():
    x = jax.random.normal(jax.random.key(2), (2, 32, 32, 3)) * 3.0 + 1.0
    model = R.ResNetTiny()
    variables = model.init(jax.random.key(0), x, train=False)
    out, new = model.apply(variables, x, train=True, mutable=["batch_stats"])
    old_mean = np.asarray(variables["batch_stats"]["bn1"]["mean"])
    new_mean = np.asarray(new["batch_stats"]["bn1"]["mean"])
    assert not np.allclose(old_mean, new_mean)
    # Train mode normalises with batch statistics: per-channel mean of the BN output ~ bias = 0.
    stem_pre = jax.lax.conv_general_dilated(
        x,
        variables["params"]["conv1"]["kernel"],
        (2, 2),
        ((3, 3), (3, 3)),
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
    )
    batch_mean = np.asarray(stem_pre.mean(axis=(0, 1, 2)))
    np.testing.assert_allclose(new_mean, 0.1 * batch_mean, rtol=1e-4, atol=1e-6)
    # eval mode does not need (or accept) a mutable batch_stats and differs from train mode.
    out_eval = model.apply(variables, x, train=False)
    assert not np.allclose(out["layer4"], out_eval["layer4"])

    frozen = R.ResNetTiny(frozen_bn=True)
    out_f, new_f = frozen.apply(variables, x, train=True, mutable=["batch_stats"])
    jax.tree.map(np.testing.assert_array_equal, new_f["batch_stats"], variables["batch_stats"])
    np.testing.assert_allclose(out_f["layer4"], out_eval["layer4"], rtol=1e-6, atol=1e-6)


def test_frozen_mask():
    params = abstract_variables(R.ResNetTinyBottleneck())["params"]
    nested = {"backbone": params, "head": {"conv": {"kernel": 0, "bias": 0}}}

    def frozen_paths(mask):
        return {"/".join(k) for k, v in _leaves_with_paths(mask).items() if v}

    bn_only = frozen_paths(R.frozen_mask(nested, frozen_bn=True, root=("backbone",)))
    assert "backbone/bn1/scale" in bn_only
    assert "backbone/layer2_0/downsample_bn/bias" in bn_only
    assert "backbone/layer3_0/bn3/scale" in bn_only
    assert not any("conv" in p for p in bn_only)
    n_bn = sum(1 for k in _leaves_with_paths(params) if "bn" in k[-2])
    assert len(bn_only) == n_bn

    stages = frozen_paths(R.frozen_mask(nested, frozen_stages=1, root=("backbone",)))
    assert {p.split("/")[1] for p in stages} == {"conv1", "bn1", "layer1_0"}
    assert frozen_paths(R.frozen_mask(nested, root=("backbone",))) == set()
    mask = R.frozen_mask(nested, frozen_bn=True, frozen_stages=4, root=("backbone",))
    assert jax.tree.structure(mask) == jax.tree.structure(nested)
    assert frozen_paths(mask) == {"backbone/" + "/".join(k) for k in _leaves_with_paths(params)}


# ----------------------------------------------------------------------------------- import


@pytest.mark.parametrize("depth,ctor", [(18, R.ResNet18), (50, R.ResNet50)])
def test_torchvision_mapping_is_complete(depth, ctor):
    kind, blocks = _ARCH[depth]
    shapes = torchvision_shapes(kind, blocks)
    sd = random_state_dict(shapes, seed=depth)
    abstract = abstract_variables(ctor())
    variables = R.from_torchvision(sd, abstract)
    flat = _leaves_with_paths(variables)
    used = [k for k in shapes if not k.startswith("fc.") and not k.endswith("num_batches_tracked")]
    assert len(flat) == len(used)  # every Flax leaf is one torchvision key and vice versa
    for path, leaf in flat.items():
        want = _leaves_with_paths(abstract)[path]
        assert leaf.shape == want.shape and leaf.dtype == want.dtype, path
    exported = export_torchvision(variables, shapes)
    assert set(exported) == set(used)
    for k in used:
        np.testing.assert_array_equal(exported[k], sd[k], err_msg=k)
        collection, path, _ = flax_location(k)
        assert R.torchvision_key(collection, path) == k


def test_import_errors_name_the_keys():
    shapes = torchvision_shapes("basic", (1, 1, 1, 1), width=8)
    sd = random_state_dict(shapes)
    abstract = abstract_variables(R.ResNetTiny())
    R.from_torchvision(sd, abstract)  # complete

    broken = dict(sd)
    del broken["layer2.0.downsample.1.running_var"]
    broken["layer1.0.conv3.weight"] = np.zeros((8, 8, 1, 1), np.float32)
    broken["layer3.0.conv1.weight"] = np.zeros((32, 16, 1, 1), np.float32)
    with pytest.raises(R.WeightImportError) as info:
        R.from_torchvision(broken, abstract)
    err = info.value
    assert err.missing == ["layer2.0.downsample.1.running_var"]
    assert err.unexpected == ["layer1.0.conv3.weight"]
    assert err.mismatched == [("layer3.0.conv1.weight", (32, 16, 1, 1), (32, 16, 3, 3))]
    for text in ("layer2.0.downsample.1.running_var", "layer1.0.conv3.weight", "(32, 16, 3, 3)"):
        assert text in str(err)
    assert isinstance(err, Jaxvision3dError)

    with pytest.raises(R.WeightImportError, match="missing keys.*head.dense.weight"):
        R.from_torchvision(sd, {"params": {"head": {"dense": {"kernel": np.zeros((2, 2))}}}})
    with pytest.raises(R.WeightImportError, match="root"):  # a leaf no ResNet has
        R.from_torchvision(sd, {"params": {"head": {"alpha": np.zeros(())}}})


def test_three_stage_backbone_skips_absent_stage():
    shapes = torchvision_shapes("bottleneck", (1, 1, 1, 1), width=4)
    sd = random_state_dict(shapes)
    abstract = abstract_variables(R.ResNetTinyBottleneck(num_stages=3))
    variables = R.from_torchvision(sd, abstract)
    assert "layer4_0" not in variables["params"]
    with pytest.raises(R.WeightImportError) as info:
        R.from_torchvision(sd, abstract, skip_absent_stages=False)
    assert info.value.unexpected and all(k.startswith("layer4.") for k in info.value.unexpected)


def test_nested_root_leaves_other_modules_untouched():
    shapes = torchvision_shapes("basic", (1, 1, 1, 1), width=8)
    sd = random_state_dict(shapes)
    inner = abstract_variables(R.ResNetTiny())
    head = np.arange(4.0).reshape(2, 2)
    variables = {
        "params": {"backbone": inner["params"], "head": {"kernel": head}},
        "batch_stats": {"backbone": inner["batch_stats"]},
    }
    out = R.from_torchvision(sd, variables, root=("backbone",))
    assert out["params"]["head"]["kernel"] is head
    np.testing.assert_array_equal(
        out["params"]["backbone"]["conv1"]["kernel"], sd["conv1.weight"].transpose(2, 3, 1, 0)
    )


@pytest.mark.parametrize(
    "ctor,kind,width,output_stride",
    [(R.ResNetTiny, "basic", 8, 32), (R.ResNetTinyBottleneck, "bottleneck", 4, 8)],
)
def test_export_import_roundtrip_gives_same_outputs(ctor, kind, width, output_stride):
    model = ctor(output_stride=output_stride)
    x = jax.random.normal(jax.random.key(3), (2, 40, 56, 3))
    variables = model.init(jax.random.key(4), x, train=False)
    # Make running statistics non-trivial so the batch_stats mapping matters.
    variables = jax.tree.map(lambda a: a, variables)
    variables["batch_stats"] = jax.tree.map(
        lambda a: a + 0.1 * jax.random.uniform(jax.random.key(a.size), a.shape),
        variables["batch_stats"],
    )
    shapes = torchvision_shapes(kind, (1, 1, 1, 1), width=width)
    sd = export_torchvision(variables, shapes)
    back = R.from_torchvision(sd, jax.eval_shape(lambda: variables))
    jax.tree.map(np.testing.assert_array_equal, back, variables)
    for train in (False, True):
        kw = {"mutable": ["batch_stats"]} if train else {}
        a = model.apply(variables, x, train=train, **kw)
        b = model.apply(back, x, train=train, **kw)
        jax.tree.map(np.testing.assert_array_equal, a, b)


# ----------------------------------------------------------------------------------- loaders


def test_load_npz_with_prefix(tmp_path):
    shapes = torchvision_shapes("basic", (1, 1, 1, 1), width=8)
    sd = random_state_dict(shapes)
    path = tmp_path / "w.npz"
    np.savez(
        path, **{f"core.backbone.{k}": v for k, v in sd.items()}, **{"core.head.w": np.ones(2)}
    )
    loaded = R.load_state_dict(path, prefix="core.backbone.")
    assert set(loaded) == set(sd)
    variables = R.load_pretrained(abstract_variables(R.ResNetTiny()), path, prefix="core.backbone.")
    np.testing.assert_array_equal(
        variables["batch_stats"]["layer3_0"]["bn2"]["var"], sd["layer3.0.bn2.running_var"]
    )


def test_loader_errors(tmp_path):
    with pytest.raises(R.WeightImportError, match="not found"):
        R.load_state_dict(tmp_path / "absent.npz")
    (tmp_path / "w.h5").write_bytes(b"")
    with pytest.raises(R.WeightImportError, match="unknown weight format"):
        R.load_state_dict(tmp_path / "w.h5")


def test_load_safetensors(tmp_path):
    st = pytest.importorskip("safetensors.numpy")
    sd = random_state_dict(torchvision_shapes("basic", (1, 1, 1, 1), width=8))
    st.save_file(sd, str(tmp_path / "w.safetensors"))
    loaded = R.load_state_dict(tmp_path / "w.safetensors")
    for k, v in sd.items():
        np.testing.assert_array_equal(loaded[k], v)


def test_load_pth(tmp_path):
    torch = pytest.importorskip("torch")
    sd = random_state_dict(torchvision_shapes("basic", (1, 1, 1, 1), width=8))
    torch.save(
        {"state_dict": {f"module.{k}": torch.from_numpy(v) for k, v in sd.items()}},
        str(tmp_path / "w.pth"),
    )
    loaded = R.load_state_dict(tmp_path / "w.pth")
    assert set(loaded) == set(sd)
    for k, v in sd.items():
        np.testing.assert_array_equal(loaded[k], v)


# ----------------------------------------------------------------------------------- PyTorch


def _torch_resnet(torch, kind: str, blocks, *, width: int, output_stride: int = 32):
    """A torchvision-layout ResNet feature extractor written with torch.nn only."""
    nn = torch.nn

    class Basic(nn.Module):
        expansion = 1

        def __init__(self, inplanes, planes, stride, dilation, first_dilation, downsample):
            super().__init__()
            self.conv1 = nn.Conv2d(
                inplanes, planes, 3, stride, first_dilation, first_dilation, bias=False
            )
            self.bn1 = nn.BatchNorm2d(planes)
            self.conv2 = nn.Conv2d(planes, planes, 3, 1, dilation, dilation, bias=False)
            self.bn2 = nn.BatchNorm2d(planes)
            self.relu = nn.ReLU()
            self.downsample = downsample

        def forward(self, x):
            y = self.relu(self.bn1(self.conv1(x)))
            y = self.bn2(self.conv2(y))
            r = x if self.downsample is None else self.downsample(x)
            return self.relu(y + r)

    class Bottle(nn.Module):
        expansion = 4

        def __init__(self, inplanes, planes, stride, dilation, first_dilation, downsample):
            super().__init__()
            self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
            self.bn1 = nn.BatchNorm2d(planes)
            self.conv2 = nn.Conv2d(
                planes, planes, 3, stride, first_dilation, first_dilation, bias=False
            )
            self.bn2 = nn.BatchNorm2d(planes)
            self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
            self.bn3 = nn.BatchNorm2d(planes * 4)
            self.relu = nn.ReLU()
            self.downsample = downsample

        def forward(self, x):
            y = self.relu(self.bn1(self.conv1(x)))
            y = self.relu(self.bn2(self.conv2(y)))
            y = self.bn3(self.conv3(y))
            r = x if self.downsample is None else self.downsample(x)
            return self.relu(y + r)

    block = Basic if kind == "basic" else Bottle

    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv1 = nn.Conv2d(3, width, 7, 2, 3, bias=False)
            self.bn1 = nn.BatchNorm2d(width)
            self.relu = nn.ReLU()
            self.maxpool = nn.MaxPool2d(3, 2, 1)
            inplanes, dilation, current = width, 1, 4
            for i, n in enumerate(blocks):
                planes = width * 2**i
                stride, previous = (1 if i == 0 else 2), dilation
                if stride == 2 and current * 2 > output_stride:
                    dilation, stride = dilation * 2, 1
                current *= stride
                layers = []
                for j in range(n):
                    down = None
                    out = planes * block.expansion
                    if j == 0 and (stride != 1 or inplanes != out):
                        down = nn.Sequential(
                            nn.Conv2d(inplanes, out, 1, stride, bias=False), nn.BatchNorm2d(out)
                        )
                    layers.append(
                        block(
                            inplanes,
                            planes,
                            stride if j == 0 else 1,
                            dilation,
                            previous if j == 0 else dilation,
                            down,
                        )
                    )
                    inplanes = out
                setattr(self, f"layer{i + 1}", nn.Sequential(*layers))
            self.fc = nn.Linear(inplanes, 10)

        def forward(self, x):
            feats = {}
            x = self.relu(self.bn1(self.conv1(x)))
            feats["stem"] = x
            x = self.maxpool(x)
            for i in range(len(blocks)):
                x = getattr(self, f"layer{i + 1}")(x)
                feats[f"layer{i + 1}"] = x
            return feats

    return Net()


@pytest.mark.parametrize(
    "name,kind,blocks,width,output_stride",
    [
        ("resnet18", "basic", (2, 2, 2, 2), 64, 32),
        ("tiny_bottleneck_os8", "bottleneck", (2, 1, 2, 1), 4, 8),
        ("tiny_basic_os16", "basic", (1, 2, 1, 2), 8, 16),
    ],
)
def test_matches_pytorch(name, kind, blocks, width, output_stride):
    torch = pytest.importorskip("torch")
    torch.set_num_threads(1)
    shapes = torchvision_shapes(kind, blocks, width=width, num_classes=10)
    sd = random_state_dict(shapes, seed=5)
    net = _torch_resnet(torch, kind, blocks, width=width, output_stride=output_stride)
    net.load_state_dict({k: torch.from_numpy(np.asarray(v)) for k, v in sd.items()}, strict=True)

    block = R.BasicBlock if kind == "basic" else R.Bottleneck
    model = R.ResNet(stage_sizes=blocks, block_cls=block, width=width, output_stride=output_stride)
    variables = R.from_torchvision(sd, abstract_variables(model))
    x = np.random.default_rng(6).normal(size=(2, 3, 45, 62)).astype(np.float32)
    x_nhwc = jnp.asarray(x.transpose(0, 2, 3, 1))

    def compare(ours, theirs):
        for k in theirs:
            t = theirs[k].detach().numpy().transpose(0, 2, 3, 1)
            o = np.asarray(ours[k])
            assert o.shape == t.shape, k
            scale = max(1.0, float(np.abs(t).max()))
            assert np.abs(o - t).max() <= 1e-4 * scale, (k, np.abs(o - t).max(), scale)

    net.eval()
    with torch.no_grad():
        theirs = net(torch.from_numpy(x))
    compare(model.apply(variables, x_nhwc, train=False), theirs)

    # Train mode: batch statistics; same outputs, same running mean; torch's running_var uses the
    # unbiased batch variance, Flax's the biased one (documented difference).
    net.train()
    with torch.no_grad():
        theirs = net(torch.from_numpy(x))
    ours, new = model.apply(variables, x_nhwc, train=True, mutable=["batch_stats"])
    compare(ours, theirs)
    tsd = net.state_dict()
    np.testing.assert_allclose(
        new["batch_stats"]["bn1"]["mean"], tsd["bn1.running_mean"].numpy(), rtol=1e-4, atol=1e-5
    )
    n = 2 * theirs["stem"].shape[2] * theirs["stem"].shape[3]
    var_batch_t = (tsd["bn1.running_var"].numpy() - 0.9 * sd["bn1.running_var"]) / 0.1
    var_batch_f = (np.asarray(new["batch_stats"]["bn1"]["var"]) - 0.9 * sd["bn1.running_var"]) / 0.1
    np.testing.assert_allclose(var_batch_t, var_batch_f * n / (n - 1), rtol=1e-3)


def test_frozen_backbone_in_a_train_step():
    """YOLOStereo3D-style frozen BN (+ frozen stem) through make_optimizer and make_train_step."""
    from jaxvision3d.train import loop, optimizers, state

    model = R.ResNetTiny(frozen_bn=True)
    x = jax.random.normal(jax.random.key(0), (2, 32, 32, 3))
    variables = model.init(jax.random.key(1), x, train=False)

    def loss_fn(params, batch_stats, batch, key):
        out, upd = model.apply(
            {"params": params, "batch_stats": batch_stats}, batch, train=True,
            mutable=["batch_stats"],
        )  # fmt: skip
        loss = jnp.mean(out["layer4"] ** 2)
        return loss, ({"l2": loss}, upd["batch_stats"])

    mask = functools.partial(R.frozen_mask, frozen_bn=True, frozen_stages=0)
    tx, _ = optimizers.make_optimizer(
        optimizers.default_config(name="sgd", lr=0.1), frozen_mask=mask
    )
    st = state.create_train_state(variables, tx)
    new, metrics = jax.jit(loop.make_train_step(loss_fn, tx))(st, x, jax.random.key(2))
    assert float(metrics["l2_updates"]) > 0
    frozen = _leaves_with_paths(mask(st.params))
    old_p, new_p = _leaves_with_paths(st.params), _leaves_with_paths(new.params)
    for path, is_frozen in frozen.items():
        same = np.array_equal(old_p[path], new_p[path])
        assert same == is_frozen, path
    jax.tree.map(np.testing.assert_array_equal, new.batch_stats, st.batch_stats)
