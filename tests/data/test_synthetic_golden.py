# ruff: noqa: E501  (the golden table: one key and its 64-digit hash per line)
"""Golden hashes of the synthetic world's outputs (jaxvision3d.data.synthetic).

A refactoring guard: the SHA-256 of every array and file the generator produces for a few tiny
scenes, views and written data sets, as the code produced them when this test was written
(``generate_scene``, ``render_view`` pinhole and fisheye, labels, LiDAR points, the KITTI object
and odometry files). Any change of an output bit, of the RNG call order or of a dtype fails it.

Exactness: the outputs are bytes (no rounding is hashed). Nothing here depends on the thread
count: OpenCV's threads split independent pixels and the only BLAS products are 3-term dot
products per row. They can depend on the numpy / OpenCV build and the CPU's SIMD dispatch
(numpy's float32 ``sin``/``cos``/``exp`` kernels differ between instruction sets in the last
bit), so the hashes are pinned to the numpy and OpenCV versions they were made with; with other
versions the test skips. To regenerate after an intended change of the outputs::

    python -c "from tests.data.test_synthetic_golden import digests; \\
        [print(f'    {k!r}: {v!r},') for k, v in digests().items()]"
"""

from __future__ import annotations

import dataclasses
import hashlib
import pathlib
import tempfile

import cv2
import numpy as np
import pytest

from jaxvision3d.data import synthetic as S

TINY = S.camera_preset("kitti", height=48, width=160)
FISH = S.camera_preset("kitti360_fisheye", height=48, width=48)
SEED = 6  # a two-lane road: lane changes and crossings (see test_synthetic_motion.py)

NUMPY_VERSION = "2.4.6"
CV2_VERSION = "5.1.0"


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _array(a) -> str:
    """Hash of an array's dtype, shape and bytes (C order)."""
    a = np.ascontiguousarray(np.asarray(a))
    return _sha(f"{a.dtype.str}{a.shape}".encode() + a.tobytes())


def _fields(out: dict, prefix: str, obj) -> None:
    """Hashes every field of a dataclass or plain object (recursively), array or scalar."""
    if dataclasses.is_dataclass(obj):
        items = [(f.name, getattr(obj, f.name)) for f in dataclasses.fields(obj)]
    else:  # e.g. Road: its public attributes (not its lazily built caches)
        items = [(k, v) for k, v in sorted(vars(obj).items()) if not k.startswith("_")]
    for name, value in items:
        key = f"{prefix}.{name}"
        if value is None or isinstance(value, (str, bool, int, float)):
            out[key] = _sha(repr(value).encode())
        elif isinstance(value, np.ndarray) or np.isscalar(value):
            out[key] = _array(value)
        elif isinstance(value, (tuple, list)):
            for k, item in enumerate(value):
                _fields(out, f"{key}[{k}]", item)
        else:
            _fields(out, key, value)


def _scene(out: dict, prefix: str, scene: S.Scene) -> None:
    _fields(out, prefix, scene)
    for t in (0.0, 0.7):
        out[f"{prefix}.boxes@{t}"] = _array(scene.object_boxes(t))
        out[f"{prefix}.ego_pose@{t}"] = _array(scene.ego_pose(t))


def _files(out: dict, prefix: str, root: pathlib.Path) -> None:
    for path in sorted(p for p in root.rglob("*") if p.is_file() and p.name != "manifest.json"):
        out[f"{prefix}/{path.relative_to(root).as_posix()}"] = _sha(path.read_bytes())


def digests() -> dict[str, str]:
    """SHA-256 of every output of the tiny scenes, views and data sets below."""
    out: dict[str, str] = {}
    # Object frames: scenes without ego motion, both pinhole views, labels, LiDAR.
    for i in range(2):
        frame = S.render_object_frame(i, seed=SEED, rig=TINY)
        _scene(out, f"object{i}.scene", frame.scene)
        _fields(out, f"object{i}.left", frame.left)
        _fields(out, f"object{i}.right", frame.right)
        for name, value in frame.labels.items():
            out[f"object{i}.labels.{name}"] = _array(value)
        out[f"object{i}.label_lines"] = _sha("\n".join(S.format_label_lines(frame.labels)).encode())
        out[f"object{i}.velodyne"] = _array(frame.velodyne)
    # A sequence scene with crossing road users, rendered while they move.
    seq = S.sequence_scene(0, seed=SEED, rig=TINY, num_frames=20, crossing=True)
    _scene(out, "crossing.scene", seq)
    for camera in (2, 3):
        _fields(out, f"crossing.view{camera}", S.render_view(seq, TINY, time=1.2, camera=camera))
    # Fisheye views (ray tables, windows by cones), with the ego body painted.
    fish = S.sequence_scene(1, seed=SEED, rig=FISH, num_frames=4)
    _scene(out, "fisheye.scene", fish)
    view = S.render_view(fish, FISH, time=0.2, camera=3)
    _fields(out, "fisheye.view3", view)
    _fields(out, "fisheye.painted3", S.paint_ego_vehicle(view, FISH, 3))
    # Written data sets: every file.
    with tempfile.TemporaryDirectory() as tmp:
        root = pathlib.Path(tmp)
        S.write_object_dataset(root / "object", num_frames=2, seed=SEED, rig=TINY)
        _files(out, "object_dataset", root / "object")
        S.write_sequence_dataset(
            root / "sequence", num_frames=2, seed=SEED, rig=TINY, vo_points=40, crossing=True
        )
        _files(out, "sequence_dataset", root / "sequence")
        S.write_sequence_dataset(root / "fisheye", num_frames=2, seed=SEED, rig=FISH, vo_points=20)
        _files(out, "fisheye_dataset", root / "fisheye")
    return out


GOLDEN: dict[str, str] = {
    "object0.scene.road.grid_margin": "2e12c864ec5ae8d3f0e2921625d48a7ef0adf5b5ba4eeb561cf409fc11c888f6",
    "object0.scene.road.grid_resolution": "d84bdb34d4eeef4034d77e5403f850e35bc4a51b1143e3a83510e1aaad839748",
    "object0.scene.road.lane_width": "bf5a6ba34a0e230d56a84d6a5df60a61910b6e68e46fab17e40a12dc16d7dad8",
    "object0.scene.road.lanes": "d4735e3a265e16eee03f59718b9b5d03019c07d8b6c51f90da3a666eec13ab35",
    "object0.scene.road.psi": "bd96aeae5d16ee5460e9c44b33633a18cdeae838ad24a6e2a9470f3a3a5d6208",
    "object0.scene.road.s": "94b87cb6452955c29463a686a7bf6c1746f97dfe50cf2311c16f129c4c4473ee",
    "object0.scene.road.sides[0].bike": "8aed642bf5118b9d3c859bd4be35ecac75b6e873cce34e7b6f554b06f75550d7",
    "object0.scene.road.sides[0].parking": "8771a6c04174b7f719ebdeca5db87304a72a118a5629a5e2ce9ef7d62158b728",
    "object0.scene.road.sides[0].sidewalk": "17160082e352ec8ddebfdadc01c7c88c04b0c658747c8db6f8a953ff7d26be45",
    "object0.scene.road.sides[0].kerb": "a30a043314fa89294fa2c1c989a01fbb5329e5c085a5c5a8d27317656de24ae0",
    "object0.scene.road.sides[1].bike": "9f29a130438b81170b92a42650f9a94291ecad60bd47af2a3886e75f7f728725",
    "object0.scene.road.sides[1].parking": "8771a6c04174b7f719ebdeca5db87304a72a118a5629a5e2ce9ef7d62158b728",
    "object0.scene.road.sides[1].sidewalk": "617ddda7a6e7041137766342e988ff611852c4805a6ed2b6c7b81bfe50639669",
    "object0.scene.road.sides[1].kerb": "a30a043314fa89294fa2c1c989a01fbb5329e5c085a5c5a8d27317656de24ae0",
    "object0.scene.road.x": "89850917b561a66ade1400c4882780d27afe070016c759c902ff61291758047b",
    "object0.scene.road.z": "b2e33f0949ab35c27a781c051740388e4620c52eb1aaad7b9be6e2118d6a5554",
    "object0.scene.mount_height": "b7e2620d0beba2d24e4638073e3fb22b4a2b4fda900c0108b5de57bd08412ea5",
    "object0.scene.lighting.sun": "db7ff05c67c7bb06048d8e3244a2ce8b97d0701752ad8c10475bba0640044a60",
    "object0.scene.lighting.sun_color": "71e135170e1ae5f468d9b3ac71b120649c3c61ddcbd67a624470ccdc8ba5d14a",
    "object0.scene.lighting.ambient": "2fe8a1c60f33fbd47032cabf4805fe3323572abd42ec4f9afa11b3d4923dc413",
    "object0.scene.lighting.sky_zenith": "799b89e7fb20f7f13430ac72f1ccab26c3c532f6a8e7c76ebcc5cd76bc3c3592",
    "object0.scene.lighting.sky_horizon": "9364e045eea30a7a6e475a121afb45a3f283c0e6b8b892d0e7a56925a0706add",
    "object0.scene.lighting.fog_distance": "fd543b15550086e5763a1e315f5506393fbcb0c4b2aac3cabc5ef2047118744f",
    "object0.scene.lighting.exposure": "d75c01e3675998b13490a3be0b09a065f46a1581912d3b7e6397c1744f85e881",
    "object0.scene.lighting.shadows": "3cbc87c7681f34db4617feaa2c8801931bc5e42d8d0f560e756dd4cd92885f18",
    "object0.scene.obj_class": "8335d420ed2f521292593777b74138ea3572e36b1e4dfabdb7c24fbd25190441",
    "object0.scene.obj_dims": "f52919172eacab9fa990d4b907f110575876c2108cd46828d11883029519f601",
    "object0.scene.obj_s": "5a288ff2c09a942119dfe1088c67332565978594f02fc1909dbec01d21fb47f5",
    "object0.scene.obj_d": "94adb16f33d0d2967f75d0891faf262767a37c6e8fd791b646b32dda2cea6182",
    "object0.scene.obj_v": "f9e8858815f74bbd01bf4db97a83948e06b4af55a410939af1b9fc75cfac9a86",
    "object0.scene.obj_yaw": "3f41339718787c47b0150bf9168dd6e4a18a2ddb9549185617531eb6f3228d44",
    "object0.scene.parts.center": "32ef1c73569bdeda7c73b69c1cf118b1e3a3d75a65145a109b6364665dc5de9e",
    "object0.scene.parts.half": "675450dedc91f5d459df3d774374a376dc2e132631826003f19e16c4532ab4c0",
    "object0.scene.parts.yaw": "bf922e8d3949af67108a6d10654410b2cda4e8f6b3590fa7efa3c5fd205f3cf1",
    "object0.scene.parts.material": "94195e54c31ea99edbc6c4e06cc87379cad76fd2b34c96347d93c9f7f2e78d57",
    "object0.scene.parts.colour": "ebfd39ead2a29d5b09a33810e925097256e97fedbb7eb146df1aa1b6856e931a",
    "object0.scene.parts.seed": "7e1827b7be0371db3b43f86ed3cb6308a6eb25cf327ae46d8e7f03687a177e41",
    "object0.scene.parts.owner": "8b0e92905d42ae2439e2611dcba0a605c36e255a43a678de7eb5ee0bdb233d1c",
    "object0.scene.structures.center": "9bebb184b4204a7c854337aae3f33b77f898c20c5bc7768d745c8aa1e15ae1ab",
    "object0.scene.structures.half": "b115a495321f8a94e7f767448224bd0754addb49817f574366ce5f2a871a88d7",
    "object0.scene.structures.yaw": "f785fce4f70978827feb154c620b83e8a37c14e5963630a40412ebf71050112c",
    "object0.scene.structures.material": "2e6595e1b5897fcf28e4f1a6ae52e41ff484003ad20f23157207be3d81fa6313",
    "object0.scene.structures.colour": "0ee68ee920d84ac3714822af6fcaf9f8c57e2d1f347e3dd6e71591a60cc1db5f",
    "object0.scene.structures.seed": "f6deaca77b58cb752532fe46bef551fa942f11345c5b816c34580210789fbad4",
    "object0.scene.structures.owner": "178318769b42acc2379bb2d5f7b510e1ec2271e447d72c029b979f96cd4ba4cf",
    "object0.scene.ego": "dc937b59892604f5a86ac96936cd7ff09e25f18ae6b758e8014a24c7fa039e91",
    "object0.scene.seed": "e7f6c011776e8db7cd330b54174fd76f7d0216b612387a5ffcfb81e6f0919683",
    "object0.scene.asphalt_tone": "6ec413629039fa5dc76ed231e1d1890a93a9573886622848c4c328d2ef3fe52b",
    "object0.scene.lateral": "dc937b59892604f5a86ac96936cd7ff09e25f18ae6b758e8014a24c7fa039e91",
    "object0.scene.boxes@0.0": "4328c0ac4ada642471ec650a20bcd9f60421d52794c3e2f1b668025e0ddae9ac",
    "object0.scene.ego_pose@0.0": "7e3e36dcd7b33a5e2b8a1ed0414ee18c5e8dcc8479e7d6968293abd4d477f47b",
    "object0.scene.boxes@0.7": "4873702d3491a5152531f2f8eac9f979dffac456bfe64159dd2f319fa6befec3",
    "object0.scene.ego_pose@0.7": "7e3e36dcd7b33a5e2b8a1ed0414ee18c5e8dcc8479e7d6968293abd4d477f47b",
    "object0.left.image": "4e71b3fe0ccc8a8cd200d25383bdc6e4caf86778e34497b4773499aceb518197",
    "object0.left.depth": "d9781e4e5dd830ea37298ce94de3657b7d4057bb6afbc776daaa7637f44e6d5d",
    "object0.left.distance": "f73b1c7dfe73ba1340a5f2ff161e708de950ffffe04391322e67d352c3b232dc",
    "object0.left.instance": "72c8d5358409bd2da27b040394306cd420641638eb08db79dcb90f202dfb5126",
    "object0.left.surface": "6e05deadbd3cbade9f6f6628bf656efef3075d9fea6f2e3a26c6a399c8b08fa0",
    "object0.left.reflectance": "15703712ef83a8c3b6a3a3f3f47516b535e40081a73885c317147cdd4a959cf0",
    "object0.left.amodal_pixels": "42ce0b5c67d1ae4e2f443a89f19e461bc2bedb3194c2052109ca35c0a6ac52c8",
    "object0.left.visible_pixels": "170f7c64597267b4b6c1446d74e4e4c47ef94f2ab2b8b45ebb6c8a1becd89af3",
    "object0.left.visible_box": "993e99bd412f32556a42b065d3e70183eb09d17aacec72cd2250e49380f399c3",
    "object0.left.T_world_cam": "7e3e36dcd7b33a5e2b8a1ed0414ee18c5e8dcc8479e7d6968293abd4d477f47b",
    "object0.left.time": "8aed642bf5118b9d3c859bd4be35ecac75b6e873cce34e7b6f554b06f75550d7",
    "object0.right.image": "c260729613615e94b9b0df9c85865c8ee78e8df6f6ec562ffd98ecf6226532ea",
    "object0.right.depth": "3219efac042d406306f94eb64594c4c8286789531965d57874b85bf6654894a4",
    "object0.right.distance": "62f39dfddde468f25743cb2678699bc8bd731b7b013523b9bc9670b832b31f7f",
    "object0.right.instance": "83f976d21df010d49b7e331af8a0519d9566951bbb6da9a315405434e05aa7d5",
    "object0.right.surface": "d31164885fd80c5f4a15d0a883a54dcd7834894a9962b077254a159d4725343c",
    "object0.right.reflectance": "ae1f88c2d76d9c25345d90c1a1f0283b2e1a29c0964f67f158517119e500c53f",
    "object0.right.amodal_pixels": "f1d7afed0492f38cd54fe5476df0780a065b3dfc264dcecd4394818365d1b392",
    "object0.right.visible_pixels": "4681dda16e3e61088e85a1c96c9eaa20f76eb9b2995a149316a52b29b79e4c05",
    "object0.right.visible_box": "5e87e01b4a5f7473cd52dd41c575eb45e3bc7dc6b18c93ac08c7eb366bc76668",
    "object0.right.T_world_cam": "d3d1d87e0378d935c8a14bcf6f635c0c31f6b3ac7e44aadb89a11183367bb7bd",
    "object0.right.time": "8aed642bf5118b9d3c859bd4be35ecac75b6e873cce34e7b6f554b06f75550d7",
    "object0.labels.name": "5bdd66036b0003a97d3827b401618bdb730eaab5c3229e6cfae337d6fb1297cf",
    "object0.labels.truncated": "a589f59fd345c085d62b72e754253f2432a5f4c18e34b299d257f4f0a6f988f6",
    "object0.labels.occluded": "af1eb0c8c8afcf2012a0bc57706aab53992b5fb64ad613508fcbbbdc0c8130a9",
    "object0.labels.alpha": "7747c6edd2cbcc67ba1b29f26c8e770c9f9853dbe59d3a40e57137b9bdff1021",
    "object0.labels.bbox": "74fd2aae494e6ee082811a73ea0528717ae6f000f0d499e33586fe0296b8645a",
    "object0.labels.dimensions": "22a1914c05b56d4c03a97dc3e8dc42185c5cca5373e2f73f118feba0a2995da0",
    "object0.labels.location": "ccdf8017ca6bd55c3619f53b25323fc0079f75bb8b3b5fe4e081d6705c8dda5a",
    "object0.labels.rotation_y": "e69ccac2a57d35d8b11e151c7cbe6da461d48d2651c0babcc9ed3397bf35c2fa",
    "object0.labels.object_index": "7130918c247bbe316cd20f146306b2e4087e09db2a1f40e4e503208c203b4f8a",
    "object0.labels.visible_fraction": "70e74caa8e6c9e8bce1e2b7888ec93863d6c0078c39a478359451ecfca82703c",
    "object0.labels.visible_pixels": "f71659e50d9e028ddcb7e299d73c503b8eadae5fe0ef86399ba8ae2dd1f14e51",
    "object0.label_lines": "9ac794c5800cb5dfc392cc36c8ab7ad18aa520503d8d823895fda66f0faf217e",
    "object0.velodyne": "f5b52b3aed76c794aff322fe65fd75f99b4a9a8fddb359d5e4b93be6ef7d5a5b",
    "object1.scene.road.grid_margin": "2e12c864ec5ae8d3f0e2921625d48a7ef0adf5b5ba4eeb561cf409fc11c888f6",
    "object1.scene.road.grid_resolution": "d84bdb34d4eeef4034d77e5403f850e35bc4a51b1143e3a83510e1aaad839748",
    "object1.scene.road.lane_width": "059e342ea034a54c7719eee8e126697ebc8bfb44126fe604009ff3401cf46ea9",
    "object1.scene.road.lanes": "6b86b273ff34fce19d6b804eff5a3f5747ada4eaa22f1d49c01e52ddb7875b4b",
    "object1.scene.road.psi": "6b0b50a64dfbc69eb123dec0dd70e55d6631bbdb2123672757cebdf2ccd92db6",
    "object1.scene.road.s": "94b87cb6452955c29463a686a7bf6c1746f97dfe50cf2311c16f129c4c4473ee",
    "object1.scene.road.sides[0].bike": "9f29a130438b81170b92a42650f9a94291ecad60bd47af2a3886e75f7f728725",
    "object1.scene.road.sides[0].parking": "8aed642bf5118b9d3c859bd4be35ecac75b6e873cce34e7b6f554b06f75550d7",
    "object1.scene.road.sides[0].sidewalk": "2b7ce56d76180de4bad5d50af38d2901c444df8293626af5154286bad8ca7728",
    "object1.scene.road.sides[0].kerb": "a30a043314fa89294fa2c1c989a01fbb5329e5c085a5c5a8d27317656de24ae0",
    "object1.scene.road.sides[1].bike": "9f29a130438b81170b92a42650f9a94291ecad60bd47af2a3886e75f7f728725",
    "object1.scene.road.sides[1].parking": "8771a6c04174b7f719ebdeca5db87304a72a118a5629a5e2ce9ef7d62158b728",
    "object1.scene.road.sides[1].sidewalk": "28bf3c96141293dbbe1ed02e973ccbc9a68bf4c04a0f6e33c92e51aeb115ae80",
    "object1.scene.road.sides[1].kerb": "a30a043314fa89294fa2c1c989a01fbb5329e5c085a5c5a8d27317656de24ae0",
    "object1.scene.road.x": "fbb96a403f001796f18b1ffb5fa78d0722746d6155bbdf9fa4d95e548be74783",
    "object1.scene.road.z": "4559c417479a0e13b44e102d184eecf3b7599952ebf8cfefccac9085e67635b9",
    "object1.scene.mount_height": "b7e2620d0beba2d24e4638073e3fb22b4a2b4fda900c0108b5de57bd08412ea5",
    "object1.scene.lighting.sun": "7234706b385da37d9530828bf5830d66d2fc7618ac60a2c5887e8c9ddd7a0636",
    "object1.scene.lighting.sun_color": "046e042c5b13a2b5ee372aa3a24550aba8b99c175ec5c7a9240cf0a3391241cf",
    "object1.scene.lighting.ambient": "11b6d822ddeabf089c1815e394fa08307344c8069f037e6161356cb8b5e5f813",
    "object1.scene.lighting.sky_zenith": "51eed3d07725811a85a75382dd37459df17550e00f70b9b0d212ba10e26893e1",
    "object1.scene.lighting.sky_horizon": "1c38302a079f818fec2053636896bbce658f972bd3ba1809d99aeba108419244",
    "object1.scene.lighting.fog_distance": "264c7421c2970718f1b21d3de45cd01639e40a9de91d4bd2e939723c9feece83",
    "object1.scene.lighting.exposure": "437ebbfc5279aea92dd3412b40c70c16e0d3826e60a6e5844294b81de8a125c6",
    "object1.scene.lighting.shadows": "3cbc87c7681f34db4617feaa2c8801931bc5e42d8d0f560e756dd4cd92885f18",
    "object1.scene.obj_class": "1ba426347af193c218b36f47b7d8e493ec10dd7e8546e78cf4129ce9e6b72496",
    "object1.scene.obj_dims": "7c57133ba851d071258ae3cf6ab47a320cf04b1b2edaa0d7e700c1e9ac1b377d",
    "object1.scene.obj_s": "16c334b1f2648c592ffa34f6b3e61791a675d2bfa9e0c1f6277abe0310581a9d",
    "object1.scene.obj_d": "769e4d805406452e47b6a9bb1ad7ccaeed61069e740fb5e3c1c193e1052fad0f",
    "object1.scene.obj_v": "9cf1dfb40606d6c97ff90be6e8960dd92c7d1f59fe1f0e8b3e3ea6d855b17e1b",
    "object1.scene.obj_yaw": "c469f04e4d38d26a24a68199ce7d4e9d16a3b11316bdea6f7377476d5fe7ae71",
    "object1.scene.parts.center": "22b8fe57ce0f660c813959b89d5fb30c31a5fd4f795b3a46008d99ebcbefc268",
    "object1.scene.parts.half": "eecff41b0cc99df8b5f5961b5cd7b1021034a121d323ad00607a90d3de22a003",
    "object1.scene.parts.yaw": "7f85de63dd409468d9811a051ac10b8acbcebd2de359c903e3a89844a6e62209",
    "object1.scene.parts.material": "89d77c0d80909604d15a4c54d65dfc00ca6ca10c8a73d855eef08b895fdb28e5",
    "object1.scene.parts.colour": "2b98722d8ffda19a8a7fff5b4c989f344f9922d7193f15d11512a6a68897cada",
    "object1.scene.parts.seed": "0181ea64e2af16d84c58a43caab9837f759cbcaf4c8c22221ebbf454c4ed1572",
    "object1.scene.parts.owner": "a63ca6464313508793264b2f3ab6b537c262b7916b9a4a6ef802a147583bb8d4",
    "object1.scene.structures.center": "ad995407308801bb7771bd4693cf2d681c76361a56052e89391ed002dc212b1f",
    "object1.scene.structures.half": "a40ba98e9c709622eb2d511726b2adfc55aad692f3b65a25630fe827ec2a6bac",
    "object1.scene.structures.yaw": "4d709659ed4fb590b1edc16e23bd519506c581ee0ccc880720acf573509ede15",
    "object1.scene.structures.material": "a20fdef29ed92b1327d794710ca1e3c65cf3789830de213c7f8a8f6a8e85b88b",
    "object1.scene.structures.colour": "b9aa0258a4189fd282fc6aa3ae298b3d076958951fb66e85fd9e1bd4c212dba9",
    "object1.scene.structures.seed": "428562f88d313469bbf3a98d72c7faa113562b05c9180f27d65f02aa6c9383b2",
    "object1.scene.structures.owner": "c1d8e530d9e580d2ff049e7163b5f427cc9c6d4d2b9576862565af0891af1017",
    "object1.scene.ego": "dc937b59892604f5a86ac96936cd7ff09e25f18ae6b758e8014a24c7fa039e91",
    "object1.scene.seed": "e7f6c011776e8db7cd330b54174fd76f7d0216b612387a5ffcfb81e6f0919683",
    "object1.scene.asphalt_tone": "33fc8125f12bf270196ba1e83e5a29fadfbea0ae3c41578c3fd2ed5c3fe3f472",
    "object1.scene.lateral": "dc937b59892604f5a86ac96936cd7ff09e25f18ae6b758e8014a24c7fa039e91",
    "object1.scene.boxes@0.0": "4bcc82d61f5c7d39c6d5f9ad0b716d10f6106318441f59fe1aa39a857b8367d9",
    "object1.scene.ego_pose@0.0": "7e3e36dcd7b33a5e2b8a1ed0414ee18c5e8dcc8479e7d6968293abd4d477f47b",
    "object1.scene.boxes@0.7": "1150fc5b8d8046c3b9bb0aae8f18dd85bfbd4d494d6d0edfb738f93696dd92bd",
    "object1.scene.ego_pose@0.7": "7e3e36dcd7b33a5e2b8a1ed0414ee18c5e8dcc8479e7d6968293abd4d477f47b",
    "object1.left.image": "f858d6ba6621149c0e62a2278c40c792919a76f849843143186da194dd824e0e",
    "object1.left.depth": "5e4468eae3e6942485b74d750de6363739d8f7960b04fd0bc61937edef5110fd",
    "object1.left.distance": "84a5df0dfc7b9ae0e46f13de372da84399a3357026e80154cfa1c8d03f7c4c01",
    "object1.left.instance": "8f9042ad646ccecb4f14e8442b93b9d84c29861546fd47a489c2decd8c2fdd93",
    "object1.left.surface": "0e070ae9036f9f4caca255b5cca9571ca0d7be57113cc0caee64be47408fbe17",
    "object1.left.reflectance": "59b4eed17b82b1abb2fa84f442ce0e7a6e94570fd2e98cb198c3f2da7f5a10c6",
    "object1.left.amodal_pixels": "27a218205d6e075aad8656f5ab0f9d7e5749984339907db681fc16262dd142c2",
    "object1.left.visible_pixels": "ed545f943acf93e801a98cefd6dafe98b4c1597d9d4098287064702f6531bc9d",
    "object1.left.visible_box": "e45fa1b93879bda6cb466e69c85ae83686846ece3bf07a82dbfed6e2f9b9b9bc",
    "object1.left.T_world_cam": "7e3e36dcd7b33a5e2b8a1ed0414ee18c5e8dcc8479e7d6968293abd4d477f47b",
    "object1.left.time": "8aed642bf5118b9d3c859bd4be35ecac75b6e873cce34e7b6f554b06f75550d7",
    "object1.right.image": "ff0ec6e29020f533826d881b400e44bd56abc9a24a4074e86fc66c3e6c392706",
    "object1.right.depth": "13cca43775ec8bd1631e96ddf08c66a8099050b28ac2db5bc368dd05efb26a64",
    "object1.right.distance": "296d272efa98c24f41160fdcf62f90cf1540562c0cc982a3cb8cd92ecd505d28",
    "object1.right.instance": "1585d60a5e17d1a7a0864b90a270b4beaca29d7387c5021bbaa18d6958f02c00",
    "object1.right.surface": "6be07dbbc62b2cb095a93e42f3c391f25ac82cf2fa86860a3abed9c06125b693",
    "object1.right.reflectance": "a9666f2b9607ac1d8ddcb4e539a89d91c68c7ab16976ce2f4fc2da7f8644ba5b",
    "object1.right.amodal_pixels": "3ee755db0d83496598de8c070fc89e8b310f65c999b364ee9b80beac490cc8ca",
    "object1.right.visible_pixels": "1b9512d8eddea5e4d38c76e1362bbcd75c43a8528251e9800ed32c53bba734e5",
    "object1.right.visible_box": "f09beb2168e5815766b15e3c34d83643369a879ba458858bc3fe3e297c0226cc",
    "object1.right.T_world_cam": "d3d1d87e0378d935c8a14bcf6f635c0c31f6b3ac7e44aadb89a11183367bb7bd",
    "object1.right.time": "8aed642bf5118b9d3c859bd4be35ecac75b6e873cce34e7b6f554b06f75550d7",
    "object1.labels.name": "4dc43508dcaf1259d483151ab67beec831aa631b0217a7b07386e6e4922afc0b",
    "object1.labels.truncated": "918e120420335534d0e482109bd8706988345c4a6a195a097256ea2bfc2b1d45",
    "object1.labels.occluded": "d11a44e80e41c060ccfcab06a826c3db07103be6f32e1938161bb4b4c0aec8e0",
    "object1.labels.alpha": "e43a361b9c71f98d764ea88f08dccbd8729151ea6306ea0498889475d6fd4aa6",
    "object1.labels.bbox": "c15363251c9c5bd875a8f4d36c66bcf1481baed9ab0c93f0daa6f5f35e0d8f81",
    "object1.labels.dimensions": "1e846e7572c8d4ab131c80cc535b11483e449008020f2fae0f77fd86718d3f99",
    "object1.labels.location": "dcf2bb03923718b8188ee930660c9ac4207ca93d6c96457a8100c9bb3653d8dc",
    "object1.labels.rotation_y": "5236a4fc56704afce286aa3d79d87517cd0a3a5b88eff617b8afbeb959d18b7f",
    "object1.labels.object_index": "23232ea8173b6b4c84df183cdc35d966bb8a1572cb0f1fa2bca0cf7db8dde254",
    "object1.labels.visible_fraction": "66c4d01e13fb46a8cf3e320e18f191e8ba577af867ad20414400b9cffbaf2708",
    "object1.labels.visible_pixels": "0c751469c0ac3641dc66f6276ff66d7c3431fa15aacd2679da24a31416192b3b",
    "object1.label_lines": "37373ed998ba6308470aa9b1567a3c1b588e41c2134de766b52c71d100c74fe0",
    "object1.velodyne": "1210e93d88778d07f97affd19a385c27a1878691ecef41b60c9d7e37f6968321",
    "crossing.scene.road.grid_margin": "2e12c864ec5ae8d3f0e2921625d48a7ef0adf5b5ba4eeb561cf409fc11c888f6",
    "crossing.scene.road.grid_resolution": "d84bdb34d4eeef4034d77e5403f850e35bc4a51b1143e3a83510e1aaad839748",
    "crossing.scene.road.lane_width": "081eca1786733f02e9e0ad492844ee307513f0544572a0e86ed5767b2e5828c7",
    "crossing.scene.road.lanes": "d4735e3a265e16eee03f59718b9b5d03019c07d8b6c51f90da3a666eec13ab35",
    "crossing.scene.road.psi": "2d93afd76cebbe6076648c64bc362133480b89a5cfcf2f5e72823e0ee13b8715",
    "crossing.scene.road.s": "26ea20e76247f4b2c56314a8ccb404a5eefd77424cb4f63efe4e29fd8c62eeb0",
    "crossing.scene.road.sides[0].bike": "8aed642bf5118b9d3c859bd4be35ecac75b6e873cce34e7b6f554b06f75550d7",
    "crossing.scene.road.sides[0].parking": "8771a6c04174b7f719ebdeca5db87304a72a118a5629a5e2ce9ef7d62158b728",
    "crossing.scene.road.sides[0].sidewalk": "591efd1c4f406119040d78495faa1fe78ec4cc5f38f52563460e4db1116fd633",
    "crossing.scene.road.sides[0].kerb": "a30a043314fa89294fa2c1c989a01fbb5329e5c085a5c5a8d27317656de24ae0",
    "crossing.scene.road.sides[1].bike": "8aed642bf5118b9d3c859bd4be35ecac75b6e873cce34e7b6f554b06f75550d7",
    "crossing.scene.road.sides[1].parking": "8771a6c04174b7f719ebdeca5db87304a72a118a5629a5e2ce9ef7d62158b728",
    "crossing.scene.road.sides[1].sidewalk": "3670124297b0cf112386ea22ab70a43411c47c99f3491f8e1fc4e96e1129f28a",
    "crossing.scene.road.sides[1].kerb": "a30a043314fa89294fa2c1c989a01fbb5329e5c085a5c5a8d27317656de24ae0",
    "crossing.scene.road.x": "9c12dddf374262bd19a676e92ade9df895e9368797ec3d0b68be71a913e0e787",
    "crossing.scene.road.z": "0bc62ec26f7b2bc6700f643fd09656edbbc3c2fe7cc07b42fabe08ed38c5efbe",
    "crossing.scene.mount_height": "b7e2620d0beba2d24e4638073e3fb22b4a2b4fda900c0108b5de57bd08412ea5",
    "crossing.scene.lighting.sun": "22a2d2d203b1e024fcdd290066a9b265e4767d8c9653ab12a33a5dbe9fd2fad4",
    "crossing.scene.lighting.sun_color": "7237f767775d9856771e6e81ebab0f6b91a0a426e66850889e18237615cc6bd1",
    "crossing.scene.lighting.ambient": "daa54e7311b56d813afa9e44aad42302e1f8a64e5dc4c1f8c9ea9e8c77b7df06",
    "crossing.scene.lighting.sky_zenith": "c4fd11133009e69d216a95d5338386ac1367d120215b0d3c7c300a0a5f2e1eef",
    "crossing.scene.lighting.sky_horizon": "30c58b82633a973c8fa5b6241e1963a8fe1547f95c2f43ee8c1ca330b35b7555",
    "crossing.scene.lighting.fog_distance": "f23e7a366882c449c089da7a433a7c772347a580f876737288e11fce495af74a",
    "crossing.scene.lighting.exposure": "2f2dfbf6909857a0e4daa699ff2d1b4dee36265251c6c8d2e5772bbf4b7f534d",
    "crossing.scene.lighting.shadows": "3cbc87c7681f34db4617feaa2c8801931bc5e42d8d0f560e756dd4cd92885f18",
    "crossing.scene.obj_class": "424828d237449cf7fbbbcad6185ffa9a726a2a24824442233d63bc8a252ea7c4",
    "crossing.scene.obj_dims": "6a7597ce0520936e9e61333f51db52c350215322d39c62236ccb41c7a755d370",
    "crossing.scene.obj_s": "d589249c00f4ced0e91b77bc5bb3cfdd5cc659b8c63fd5ffc39b2a6e657e9502",
    "crossing.scene.obj_d": "8f8b96380396b10da6a34dd8f8f681ee3fc9a05b88a08655c7e92dbf5b38fb7c",
    "crossing.scene.obj_v": "63af12573539c2725756ad6112ed644064b5cdb0c02edab22b9514a0d0599275",
    "crossing.scene.obj_yaw": "a8e3a1f6d05001ceed348351b70cb02fcf79ced28d25e3fd82f886134224207b",
    "crossing.scene.parts.center": "a9243eda170d784ba19e989c80e4d17ee02ace6394aec740831114877ee64372",
    "crossing.scene.parts.half": "c9cce0a96f9f2a7df3a93bbb45a2603cb28f7146d1a2be68a1c6d23bf9bb632d",
    "crossing.scene.parts.yaw": "e36c218d48afbe44a072878a8e26960b1794792eaf3b577f07e18a021f5d4869",
    "crossing.scene.parts.material": "65bea054b6450465a88e298701db2ab788fd47d752688ffe8fa83860fe2b0df3",
    "crossing.scene.parts.colour": "1ac4ea0c6a282f34327c18d99fb0468699fbbea2288fcb028b740fbdd5a34e91",
    "crossing.scene.parts.seed": "b3f142fb3028e5bae381572b20e15486687eb269950da2eb46b4561055e7fd6c",
    "crossing.scene.parts.owner": "55c4df9a043fe5d0b971b3226521f9454e13ace0fd31af4bd0360bd53a851bbb",
    "crossing.scene.structures.center": "e515ff839ec5277175b3a6e43efde272dc16ed885be170c06dcf944d4be06ce6",
    "crossing.scene.structures.half": "11f646cd81a2b9bc0959f175e22f7b7deb3c0bc2acba3a78f588e67c83216c20",
    "crossing.scene.structures.yaw": "264094961755fea4e230c7c76f90b196466ab91aef32296fac3b2cce2542535b",
    "crossing.scene.structures.material": "8466c25daea92541b32ddf22288718f528390f3c8aa85a90e7dc8c89580dd9dc",
    "crossing.scene.structures.colour": "1fb765185a770dd3e35cc7c2be5caf5ef1016de0a662e03604a8365023929417",
    "crossing.scene.structures.seed": "647d4d7f049dedc64a6e7690c76c7781aa728a792ba93d2ad332910b490e0d14",
    "crossing.scene.structures.owner": "fd18eef2fcdb15d8591205a649b1ab716ca71945ee9a480d420023a013e83b60",
    "crossing.scene.ego.s0": "8aed642bf5118b9d3c859bd4be35ecac75b6e873cce34e7b6f554b06f75550d7",
    "crossing.scene.ego.d0": "d92e60227c4846763d96539eff14750cb3484abab0559207ca5a3333bd9b6ffa",
    "crossing.scene.ego.v0": "642d755ee9b82546bfa33999aa3e44cf42d566d66bdadd571fd520b772c2b35a",
    "crossing.scene.ego.accel_amp": "b35df183d1e3f9508ac5f14fddcc53ceb5c0fb73e26f913644dddd7bc3951c21",
    "crossing.scene.ego.accel_period": "9231ea292803b777efc67ba6454324ac27347dd990cd8c8b98c4467d13c5d50e",
    "crossing.scene.ego.weave_amp": "5f16544cbfbd7c5369b5d3025aa63c752916ca37c0ef566aaeb3c43c8714f903",
    "crossing.scene.ego.weave_length": "ae336c9208d05314fae0871df14a255818f43eeb9131936213a4c31232837385",
    "crossing.scene.ego.weave_phase": "6f52ccbbcc19144cad9bff24fd937504cfc7004670944eec0118130e571364b0",
    "crossing.scene.seed": "e7f6c011776e8db7cd330b54174fd76f7d0216b612387a5ffcfb81e6f0919683",
    "crossing.scene.asphalt_tone": "24968de65dbcaae2e427872511bcd7b325441dfcd51ae6cde0f376d90be5f627",
    "crossing.scene.lateral.start": "e83935c73660a06573a804891a223a8aff6db5ddb55de31faaad871a1acaf106",
    "crossing.scene.lateral.length": "4b8b3c4c58613e9f434590951fce3e193161f85aabe986a722e0a7bca384999a",
    "crossing.scene.lateral.ease": "771311d9b35e8174a417c3e84b21e146d74ea309fde30bb6f71870556132eb61",
    "crossing.scene.lateral.offset": "a2d1b927cab2a4fb2d8d063464287eef3ad7c6ac6e01e92eea1a4ac9010929d0",
    "crossing.scene.lateral.steer": "4ce92d12305ffa898353b05a8274df51530f3b3e540aae7c7180a0996508c252",
    "crossing.scene.boxes@0.0": "b7134edaf6224ae7b5e9ff3fc697cd44ce638816197e01da6cf05f82bc43b8dc",
    "crossing.scene.ego_pose@0.0": "d8045cef5740b7d795d2508f507fc7e601e3313cf8626a89be259fdf21fd8b7f",
    "crossing.scene.boxes@0.7": "78ab3386abf972e6d708af010cb6a7f5ee23b6ad66b9a47cf2b00bd26a3c2113",
    "crossing.scene.ego_pose@0.7": "bf43fb5fd44ea1cd700de3fbbcc9df86e9a4ef274b7a0d01030edaeccb9bc4f1",
    "crossing.view2.image": "ef85699e4a867bf3b94503cb88927e5008b213fcb8feb666600eb2ad075e7759",
    "crossing.view2.depth": "ec5a6d2a7db08f9fd9837dcb0d44e483696c19303863189db0067e82041eaf66",
    "crossing.view2.distance": "094757eb0b53fbd86585fe0c7a2fbd0d27e91552c97a5678279b9a2c6c7a9d52",
    "crossing.view2.instance": "d2b17427a1a2066ee45f6f364d91912b03280c924e34a80ba6a34ad7b3ccc513",
    "crossing.view2.surface": "8f557bd4ba90448eb94b496b44c6601130b6fcafee615b81f290cabdfc2f8c30",
    "crossing.view2.reflectance": "40a49c8ba4d9ece64a6350968210f73b3e1f51b2357db29aad3748cf46bd9e5f",
    "crossing.view2.amodal_pixels": "f70791fb1aeb532e702be1d0cd5d5b9a3d99e860296d1097a463e5c784d210fc",
    "crossing.view2.visible_pixels": "b115c03ac4e92b4dc770d2548b72d01d9d6368eba11055057e61a83986ea3ce2",
    "crossing.view2.visible_box": "b5af2632885405de3ae4f530153d0a50af70882ee031ff548ee79ad29cabc1b9",
    "crossing.view2.T_world_cam": "e5104eb8b5c1db55a226679190ca4aadd9828c220c3bf6373d991d91c47cf952",
    "crossing.view2.time": "77ac319bfe1979e2d799d9e6987e65feb54f61511c03552ebae990826c208590",
    "crossing.view3.image": "0a6dd933792e7d64fbf371c8f30cab331544fa69d414258fde37cab09c1ac71f",
    "crossing.view3.depth": "d7737354e76267cc5803267a6d80b7810d7e7c3e2cce51db8648c2a3a6f036bd",
    "crossing.view3.distance": "3b445010ab6a55ef89cb2dbea26cb6bdefc7bd779822ea84b8dcccacae8dc93a",
    "crossing.view3.instance": "66da8251e2ddc1c07d264ae2e912cb24486f062fcba18341b0f865d42cef9292",
    "crossing.view3.surface": "68bc71804a0067ebb94b5db99eff81ee3bc1eb2a75811cbfb2175b05bb66cd50",
    "crossing.view3.reflectance": "f6687c6e4ee32a55b2aad9dc7b436d205ffc6a8becfb3d486749a0a193cfbfb3",
    "crossing.view3.amodal_pixels": "4109b23269a7b24b1b71fe76a006c3ffe5aaeee1f822f653bb417031de91d0e4",
    "crossing.view3.visible_pixels": "b347771c7f48076a03045d6997603ea2b8b42eec1ef77ab958a7ccec0abbd6d9",
    "crossing.view3.visible_box": "dcd79798793600075f2248c765f805b0a1a71c500ed5e74487e0323099c67fe9",
    "crossing.view3.T_world_cam": "17053a18e6d13cb0234bc3d464d8865d967a8589636b7d7ceb14ab870ad92fbb",
    "crossing.view3.time": "77ac319bfe1979e2d799d9e6987e65feb54f61511c03552ebae990826c208590",
    "fisheye.scene.road.grid_margin": "2e12c864ec5ae8d3f0e2921625d48a7ef0adf5b5ba4eeb561cf409fc11c888f6",
    "fisheye.scene.road.grid_resolution": "d84bdb34d4eeef4034d77e5403f850e35bc4a51b1143e3a83510e1aaad839748",
    "fisheye.scene.road.lane_width": "18288693e981e29368567f202d8057772d9db47d01fdd25ddc26883db468b60e",
    "fisheye.scene.road.lanes": "6b86b273ff34fce19d6b804eff5a3f5747ada4eaa22f1d49c01e52ddb7875b4b",
    "fisheye.scene.road.psi": "32e79662b679b7ec8afd6e8f79de525922a4751af3af67beea19c814496181a9",
    "fisheye.scene.road.s": "fc3914520426c395a1cf00c46290641a7c87a375d46a04b26229560df651c714",
    "fisheye.scene.road.sides[0].bike": "9f29a130438b81170b92a42650f9a94291ecad60bd47af2a3886e75f7f728725",
    "fisheye.scene.road.sides[0].parking": "8771a6c04174b7f719ebdeca5db87304a72a118a5629a5e2ce9ef7d62158b728",
    "fisheye.scene.road.sides[0].sidewalk": "4ef546ff6162df4e22ed164b05d167e000896bac94fbf2cefb1ffbf7a3165d82",
    "fisheye.scene.road.sides[0].kerb": "a30a043314fa89294fa2c1c989a01fbb5329e5c085a5c5a8d27317656de24ae0",
    "fisheye.scene.road.sides[1].bike": "9f29a130438b81170b92a42650f9a94291ecad60bd47af2a3886e75f7f728725",
    "fisheye.scene.road.sides[1].parking": "8aed642bf5118b9d3c859bd4be35ecac75b6e873cce34e7b6f554b06f75550d7",
    "fisheye.scene.road.sides[1].sidewalk": "46f1b5c099473f97560ee7b65bc944874288a72a530680709f1933d91e316705",
    "fisheye.scene.road.sides[1].kerb": "a30a043314fa89294fa2c1c989a01fbb5329e5c085a5c5a8d27317656de24ae0",
    "fisheye.scene.road.x": "c558445565de27b838f9ed544451b2687fb9b6fd15498f77877d851eb6384156",
    "fisheye.scene.road.z": "21c5164b5054a5f067100349b628539b47a36ce31d8a64086cbcf4d670d800be",
    "fisheye.scene.mount_height": "9e0b4cf4674e99f35cee887f39a536d7eec76952c7ad0dac343845eae33337ea",
    "fisheye.scene.lighting.sun": "5bcf45ee862f16d716bc0516a919d4113984f0d9ef85b8e4e056212581199d46",
    "fisheye.scene.lighting.sun_color": "5b8a8c07859f1a47647089b7f19b3f80a7a5ad2a7bfd138d76e39a8d3689d32c",
    "fisheye.scene.lighting.ambient": "1347397a27ae85259ef97770c06ac12ae9521ed77f4c64cb2016938eb827a888",
    "fisheye.scene.lighting.sky_zenith": "a529eb29601c17eaae2fec61199b10162f03954fd9f5d60a8e7359a0fc13306c",
    "fisheye.scene.lighting.sky_horizon": "355001d4df0d63425f0b8d92986947b086d81fb20fb22b6bedf1a19d875e69e9",
    "fisheye.scene.lighting.fog_distance": "feedfae52a0ae7a195fc9ac820cc53499bd3cd7def4b8fb0656d276e1f952cdd",
    "fisheye.scene.lighting.exposure": "e5c98db26c872a379f1471b9b243fbed3d0c01c94da2957fe530d62b3239de01",
    "fisheye.scene.lighting.shadows": "3cbc87c7681f34db4617feaa2c8801931bc5e42d8d0f560e756dd4cd92885f18",
    "fisheye.scene.obj_class": "f22e71bf43abe57f7de9ba58d9404fc6114d16cdc087447a8a96a3cf6b881497",
    "fisheye.scene.obj_dims": "a31aba4a559ca0376e86181c549978af44606586b2f069a9df59fbeef6e7b760",
    "fisheye.scene.obj_s": "82ea19a8ad9ffc598803485dc5cd44061892c31a442324eee12404a737894d55",
    "fisheye.scene.obj_d": "c11260de5bb14ddf4c61d87f5cc4c8a293dadc7f8112b60c498bad297c7a707b",
    "fisheye.scene.obj_v": "6a1f4579a231682a687fdcf340ddf6ebee272600ec681c69590c7b1064aeadb7",
    "fisheye.scene.obj_yaw": "b5f79aed897995b56959cb57c1227d41d4fc6e4dbf77814242ad1250cdab6e1b",
    "fisheye.scene.parts.center": "c8acbdd25a8b7c8133026e7ceddd013b33332ea9daa8798360729cd002c2cb69",
    "fisheye.scene.parts.half": "64598f7ffdaab66b557cc347905c7d63ada6018ad4b3bcb34632801a92d9f865",
    "fisheye.scene.parts.yaw": "97242e2bb4bc30425ad5eaaeddeb09e4203346c0e405e14a14e062c3c91f3288",
    "fisheye.scene.parts.material": "0fa1d3f018bcf73d55c817150ee600c1242ae39a7e1701e465d1b1af41714273",
    "fisheye.scene.parts.colour": "93bc8ffe2be1467b31c9360657e03b9d7ab1d9b4b8ba864849b6cd833e69359e",
    "fisheye.scene.parts.seed": "370183c32676df3fbfc80587d4b8f195d6eaf59ca44abddc3bc786a456d4f72d",
    "fisheye.scene.parts.owner": "77a17122a2918e54e372fa2ba43d30d64603445cbbf51f82149b0e79aa7494f1",
    "fisheye.scene.structures.center": "cda78b80a7bb903a2cdd989c5dcc551216699ea269648f50d6001cd8ae03e830",
    "fisheye.scene.structures.half": "03d0ea6533f51206fe327f3ad1d20db65ac65f5a856ccb284ee615b8acf87594",
    "fisheye.scene.structures.yaw": "eccdb2d2ddfc9875d3d842094c57330fe2e663e70c6503451f3c9d02fd16297f",
    "fisheye.scene.structures.material": "98e610720c7e6359631fc75ec4f2962f71f3ce6ef9f08f9f9e80c6afb3e2aa2d",
    "fisheye.scene.structures.colour": "1541cd6b4657d8e8186d685da5d8cb82ec425593938a38896f391d31c36f4294",
    "fisheye.scene.structures.seed": "85b830c83c1a596265d341c92582f4ff6f95cf07aad3d6a6b158dd49be5c2315",
    "fisheye.scene.structures.owner": "51aa16e8e6d89e31d4566a228893891dd9dbc5912c03de239dbc2cc29c1c56f8",
    "fisheye.scene.ego.s0": "8aed642bf5118b9d3c859bd4be35ecac75b6e873cce34e7b6f554b06f75550d7",
    "fisheye.scene.ego.d0": "ed2af4df7fb4c4120bc03b8e54a1af757b2e2a0d098d1ed268a7653e94602bd3",
    "fisheye.scene.ego.v0": "96f3195167e883cfde1a967a097429febcd2d02187d833a6b1b32a9e9a5e0d55",
    "fisheye.scene.ego.accel_amp": "cb449957a8b9e0df4e2a49e447067662e275572b6dc6a4c7362988ea77490c7d",
    "fisheye.scene.ego.accel_period": "20b84c6b979fc392cf733fcb66a904fd84de95572f0e246f6e1ab66665cbf6ec",
    "fisheye.scene.ego.weave_amp": "73713e3fda03e2d7fd65caa3374e740ef5c1be0146e78e3ff8d983b8e6a35225",
    "fisheye.scene.ego.weave_length": "c800125d2cbbef42e3e72a429918426653a5a19013ec2ad32ef5dfa7b6fe0ea2",
    "fisheye.scene.ego.weave_phase": "5e0325a50e776e174a9de517f3df31675419059f22aeaff86903e194ddf66664",
    "fisheye.scene.seed": "e7f6c011776e8db7cd330b54174fd76f7d0216b612387a5ffcfb81e6f0919683",
    "fisheye.scene.asphalt_tone": "30564ad4f0eada4b4bbd7bad223ebc2d99e00b4bfee7c9d4a6e2a710acdd3a14",
    "fisheye.scene.lateral": "dc937b59892604f5a86ac96936cd7ff09e25f18ae6b758e8014a24c7fa039e91",
    "fisheye.scene.boxes@0.0": "820c6122d45ee363fc270411b03569155ed77e18b27d5c179fe434caa39326c6",
    "fisheye.scene.ego_pose@0.0": "d8045cef5740b7d795d2508f507fc7e601e3313cf8626a89be259fdf21fd8b7f",
    "fisheye.scene.boxes@0.7": "01800d844c4db4a38f9887de6601f60f7e637b32d1a3fbb77ff8300a0e524c89",
    "fisheye.scene.ego_pose@0.7": "55a8a941b0d82fe008621f4375731765e00b64ef7df7d1b5a5ca579839085939",
    "fisheye.view3.image": "f2f2fe80f30878619b9d1dff1bddd3b4b17b11184460a9a19ae26f762e46c437",
    "fisheye.view3.depth": "66c962cd68d16dcb57d8c48c43d0a127a06aae39b775e8c9be385e7215a1b78a",
    "fisheye.view3.distance": "4601fca2b04f7b558e2c58f0416a24b193d9cdbcf1087d330c7afad6cef97da0",
    "fisheye.view3.instance": "1788ea2c252082729906052c749a2bfe999081f4746ae5508bf6c560f74e60ad",
    "fisheye.view3.surface": "9fe15b9c5562d34fec5802a2a7e690cbd8504b9de37519fbecf4909b25fa0071",
    "fisheye.view3.reflectance": "ed60bb8bb56c8e5dfc518edd636e151ae8b699e6e92453281047dcadf78bddff",
    "fisheye.view3.amodal_pixels": "911c86e4b9d5b940c0be3e1a7c532ff78b5fd5f509c41811b36ee277eec79ab8",
    "fisheye.view3.visible_pixels": "1a8478f3654723b6a1b604675a19316642ccfc2bc6fc4ebc4983157cbfa3710c",
    "fisheye.view3.visible_box": "6a950f24f495f278734d402291d7c73e7bf033ab5e6914dcde6fcbc21aa0da9b",
    "fisheye.view3.T_world_cam": "271bafdd2c8962bd7aeb0c4f9a42257bb44fc12014af68e041f2b73cb8d21139",
    "fisheye.view3.time": "44896b09365746b5f7167ee4d64988a38f7f4628803cbf86224e74eeb7c69e9d",
    "fisheye.painted3.image": "dec965e4948bf3be8f246f3aade08bfde4a092ecfb5ed4f472af753225aa6cab",
    "fisheye.painted3.depth": "b29e8230aeb400ebc4ade247110e806b1f433767259e53a04dceddb1de2fd224",
    "fisheye.painted3.distance": "5104aa47438fa42d3dabd005fc08c37b9d9e57dc5e87b758a5e02ea5e1984638",
    "fisheye.painted3.instance": "1788ea2c252082729906052c749a2bfe999081f4746ae5508bf6c560f74e60ad",
    "fisheye.painted3.surface": "3b1f7a22605bb42b250e8359aac05bf4a3a1ab6518f0d6f584650eecd17d6dc9",
    "fisheye.painted3.reflectance": "fe4211d296a6a0ff82e4dce421c66c573df9d76a61889646a6d55cd0d281262c",
    "fisheye.painted3.amodal_pixels": "911c86e4b9d5b940c0be3e1a7c532ff78b5fd5f509c41811b36ee277eec79ab8",
    "fisheye.painted3.visible_pixels": "1a8478f3654723b6a1b604675a19316642ccfc2bc6fc4ebc4983157cbfa3710c",
    "fisheye.painted3.visible_box": "6a950f24f495f278734d402291d7c73e7bf033ab5e6914dcde6fcbc21aa0da9b",
    "fisheye.painted3.T_world_cam": "271bafdd2c8962bd7aeb0c4f9a42257bb44fc12014af68e041f2b73cb8d21139",
    "fisheye.painted3.time": "44896b09365746b5f7167ee4d64988a38f7f4628803cbf86224e74eeb7c69e9d",
    "object_dataset/ImageSets/train.txt": "2f901bcafc0341672d6bb8861391562829b8873341d5af8192c68c136723b3f7",
    "object_dataset/ImageSets/trainval.txt": "54360463498fa39ebbaccba4f73e9559c9bc751cad6ced907b7837e22a40ec66",
    "object_dataset/ImageSets/val.txt": "2f1ab4cf0adb400efabfa05a6c1ca3791de7c1d2edadfba882dc9c8dba1992bb",
    "object_dataset/training/calib/000000.txt": "a1d1bf24dff6ae47f4ecf45fee26e40f08592d0406242d64225fdb6e0a7ab17c",
    "object_dataset/training/calib/000001.txt": "a1d1bf24dff6ae47f4ecf45fee26e40f08592d0406242d64225fdb6e0a7ab17c",
    "object_dataset/training/depth_2/000000.png": "85a275c518e2aa365f5ac8029a56d69cf1c2a0408c5dfd9319233a0f0a2cef1a",
    "object_dataset/training/depth_2/000001.png": "edf09fa13ea06405827d0cc4d6c8a15c1e6b6f371f3cefeefca6597991cdea91",
    "object_dataset/training/image_2/000000.png": "729959f346cdbef30f83985362115e70c08eccf1882b4a2e38d318fb617269cd",
    "object_dataset/training/image_2/000001.png": "5d3bac70c2fe4aea4e00662920f74383d7e7bb3eeba7588c4157c6b7adeb0fd1",
    "object_dataset/training/image_3/000000.png": "f530d54a30eafa1cd432bac8ec9e163e355165c9d1325b11930cf5b099bddc1a",
    "object_dataset/training/image_3/000001.png": "0820470a4345593e11cef8c803114f9693aa3d889bae24632e16fe577501c214",
    "object_dataset/training/label_2/000000.txt": "2994f4ca1b4a164d695f65fc14b79a6740a32d662ac47fe339bfdf1935bc9066",
    "object_dataset/training/label_2/000001.txt": "46a3f1f5a767df5c5cc18286c65da3a58343c0f441decbf377a190a6adf32467",
    "object_dataset/training/velodyne/000000.bin": "b48507c28fe405eefa529bbb2c16e0078d7a2616d9a3a345bb6ae635f134ba02",
    "object_dataset/training/velodyne/000001.bin": "079b7d1f67ae532c0851468212be237e79ef685bb88bcd49735b3d4c9720fe49",
    "sequence_dataset/poses/00.txt": "2e138ea10b3408ec4bc9c0bac06ae9d05986ebc350fe59121044321ae8796222",
    "sequence_dataset/sequences/00/calib.txt": "5761498cca5a54e06bb3ba2b804ac0532a27819aad048aac8396c06da6927bec",
    "sequence_dataset/sequences/00/depth_2/000000.png": "7dd662d1d738a0572032b86b0f5342ca4d9089985b601d6fee37f7ce98762219",
    "sequence_dataset/sequences/00/depth_2/000001.png": "cdae93ecaed0cffc1c675d8614024be078ae9a33b07002f7e970780ce0489954",
    "sequence_dataset/sequences/00/image_2/000000.png": "9e3bb611996630cc5b1b82308482afea44f246bef18911444b39f570cf600c5e",
    "sequence_dataset/sequences/00/image_2/000001.png": "96b54e48a9f477f311158e96275b5ed6994b4cf73817b54b9a82ce20ad440d9d",
    "sequence_dataset/sequences/00/image_3/000000.png": "e5867624742e578203a2371c061a0edf15845876f0d7586e1f3823bd6e65f73f",
    "sequence_dataset/sequences/00/image_3/000001.png": "d7291f2cac7f803525a7584c490245c7108966caa4663df4a1caca48e4dfe587",
    "sequence_dataset/sequences/00/times.txt": "5ca3d779f3da51d3f251fde509a3f3ca6128e2085770c0e4383c127ca9b38d10",
    "sequence_dataset/sequences/00/vo_depth_2/000000.png": "74c77e633b39db9b69cc5a930b4ab0e04965df3f16b9dd6d0bcc00f960c11f51",
    "sequence_dataset/sequences/00/vo_depth_2/000001.png": "c7816f56ca4819606f36298b667897445fc4bb78b7ab59bff573f1b852b877bf",
    "fisheye_dataset/calibration/ego_mask_image_02.png": "266f0f900b3737dae401595389116628a58fb6985f998e8617b9ac1cb85e3399",
    "fisheye_dataset/calibration/ego_mask_image_03.png": "a367fa9d2163226915f28ba18e6f63d900e671f90aca4413e4cdf71c12886c2a",
    "fisheye_dataset/calibration/image_02.yaml": "6c56e9114ddc2de5c67d888a8ddd6bc52a7860f5ad5fe525cfc01e3300bd62f4",
    "fisheye_dataset/calibration/image_03.yaml": "063d5db34f0dcd13be2ca407736b99438de29cbe6f37fc29db3154ac89731f58",
    "fisheye_dataset/poses/00.txt": "2e138ea10b3408ec4bc9c0bac06ae9d05986ebc350fe59121044321ae8796222",
    "fisheye_dataset/sequences/00/calib.txt": "9bf7e3050ba9bf8355fb95f31e0d16673740ebad2015e29b0597bb15908895ac",
    "fisheye_dataset/sequences/00/depth_2/000000.png": "124955989df67a00aae04217240672d0091fb09ed00b7c256964c15f427054c4",
    "fisheye_dataset/sequences/00/depth_2/000001.png": "53792d813d487af11ecac2be526678971af734c2d58634d236d7f5460e98feb6",
    "fisheye_dataset/sequences/00/distance_2/000000.png": "d78117e9481d7335048645b7433070bfdec64ffa955728a778cb8810055bb578",
    "fisheye_dataset/sequences/00/distance_2/000001.png": "901158c181be258e217103ac1b5f4eb9d3251502271581293009ce9f1cefb6d6",
    "fisheye_dataset/sequences/00/image_2/000000.png": "974da4039c67e44389eb5a27792064953063dfbb395dabd733fd0a1d58046168",
    "fisheye_dataset/sequences/00/image_2/000001.png": "66f776ecb164099abbd9df93aaf30d0033e7d0303a8e71eb6e3861bed9b5ad6b",
    "fisheye_dataset/sequences/00/image_3/000000.png": "000ee91cf6927e34c75ae107e5252ad68d41ad5b4da47047808bf340a24d59aa",
    "fisheye_dataset/sequences/00/image_3/000001.png": "fa67519556068ed453a4865e838cc7a6737415e1d8e30984ae15f05b753fdca2",
    "fisheye_dataset/sequences/00/times.txt": "5ca3d779f3da51d3f251fde509a3f3ca6128e2085770c0e4383c127ca9b38d10",
    "fisheye_dataset/sequences/00/vo_depth_2/000000.png": "bd2c1dafdf2898d03689f66b18a299cbfd5524d655bc5fc15a423b940424a5eb",
    "fisheye_dataset/sequences/00/vo_depth_2/000001.png": "bb722cd2d69df0d72e1d3ec3194e19ed43c2aef44247c3d1b53f5613cac50b18",
}


def test_outputs_match_golden_hashes():
    if (np.__version__, cv2.__version__) != (NUMPY_VERSION, CV2_VERSION):
        pytest.skip(
            f"hashes made with numpy {NUMPY_VERSION} / OpenCV {CV2_VERSION}, "
            f"running numpy {np.__version__} / OpenCV {cv2.__version__}"
        )
    got = digests()
    assert sorted(got) == sorted(GOLDEN)
    wrong = [k for k in GOLDEN if got[k] != GOLDEN[k]]
    assert not wrong, f"{len(wrong)} outputs changed, e.g. {wrong[:10]}"
