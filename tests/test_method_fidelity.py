"""Method fidelity (issue 12): every loss term trains what its equation says, every exported encoder
sees in evaluation exactly the inputs training gave it, and no method's features collapse on
real data. A real recording (cartpole-swingup, RGB + depth + events, 64x64) throughout."""

import json

import numpy as np
import pytest
import torch

from mmds import encoders
from mmds.datasets.cache import load_cache
from mmds.datasets.loader import BatchLoader, LoaderConfig
from mmds.errors import MmdsError
from mmds.pretrain import PretrainConfig, pretrain
from mmds.pretrain.build import build_method
from mmds.record import CollectConfig, collect

RGB, DEPTH, EV = "observation.images.fixed", "observation.images.fixed_depth", "observation.events.fixed"
METHODS = ("a2c", "dmr", "ddm", "curl", "ae", "deepmdp", "random")


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    root = tmp_path_factory.mktemp("fidelity") / "ds"
    collect(CollectConfig(out=str(root), env="dmc:cartpole-swingup", episodes=4, max_steps=24, size=64,
                          modalities=("rgb", "depth", "events", "state"), seed=0))
    return root


def _rebuilt(run, device="cpu"):
    """The method module of a finished `mmds pretrain` run, as the trainer held it (checkpoint)."""
    resolved = json.loads((run / "config.json").read_text())
    c = resolved["config"]
    cfg = PretrainConfig(method=c["method"], encoder=c["encoder"], options=resolved["method_config"], seed=c["seed"],
                         no_attention=c["no_attention"])
    rgb = [k for k in resolved["streams"] if k == RGB]
    m, _ = build_method(cfg, resolved["streams"], rgb, tuple(resolved["image_size"]), resolved["action_dim"], device)
    m.load_state_dict(torch.load(run / "checkpoint.pt", weights_only=True)["model"])
    return m.eval(), resolved


def _env_observations(root, cache, episode: int, bins: int):
    """The episode's frames as the environment hands them to `mmds eval`: RGB (H, W, 3) uint8, depth
    (H, W) metres, events as a raw (bins, H, W) voxel grid of the frame's interval."""
    from lerobot.datasets.depth_utils import dequantize_depth

    from mmds.datasets.sidecar import read_events, sidecar_path
    from mmds.sensors.representations import voxel_grid

    lo, hi = (int(v) for v in cache.episode_bounds[episode])
    p = cache.depth_params(DEPTH)  # metres straight from the stored codes, not through the loader
    codes = torch.from_numpy(np.asarray(cache.arrays[DEPTH][lo:hi]).astype(np.float32))
    metres = dequantize_depth(codes, depth_min=p["depth_min"], depth_max=p["depth_max"], shift=p["shift"],
                              use_log=p["use_log"], output_unit="m", output_tensor=True).numpy()[:, 0]
    ev, fi = read_events(sidecar_path(root, "fixed", episode))
    t = np.asarray(cache.arrays["t_ns"]).ravel().astype(np.int64)
    period = int(np.median(np.diff(t[lo:hi])))
    out = []
    for f, g in enumerate(range(lo, hi)):
        t0 = t[g] - period if f == 0 else t[g - 1]
        out.append({"images.fixed": np.moveaxis(np.asarray(cache.arrays[RGB][g]), 0, -1),
                    "images.fixed_depth": metres[f].astype(np.float32),
                    "events.fixed": voxel_grid(ev[fi == f], bins, 64, 64, int(t0), int(t[g])),
                    "state": np.zeros(5, np.float32)})
    return list(range(lo, hi)), out


def _eval_path_features(encoder_dir, observations, alter=None, reverse_stack=False):
    """Features of `mmds eval`'s observation path: resolve -> ObservationPipe -> to_inputs -> encoder
    (``alter(source)`` / ``reverse_stack``: the negative controls)."""
    from mmds.finetune.observe import ObservationPipe, resolve, to_inputs

    source = resolve(str(encoder_dir), (), (), 64, 3, 1.0, 0)
    if alter:
        alter(source)
    pipe, feats = ObservationPipe(source), []
    with torch.no_grad():
        for i, obs in enumerate(observations):
            pipe.reset(obs) if i == 0 else pipe.push(obs)
            stacks = {k: (v[::-1].copy() if reverse_stack else v)[None] for k, v in pipe.current().items()}
            feats.append(source.encoder(to_inputs(stacks, "cpu"))[0])
    return torch.stack(feats)


@pytest.mark.parametrize("method", METHODS)
def test_exported_encoder_sees_in_eval_what_training_saw(method, real, tmp_path, monkeypatch):
    """The trainer's own module, on the training loader's frames (augmentations off), computes the
    same features as the exported encoder loaded by `mmds eval` on the same frames handed over as
    environment observations (RGB uint8, depth in metres, raw event voxel grids)."""
    run = tmp_path / method
    pretrain(PretrainConfig(method=method, data=str(real), steps=2, batch_size=8, frame_stack=2, out=str(run),
                            tensorboard=False, checkpoint_every=1, options={"updates_per_batch": 1} if method == "a2c"
                            else {}))
    m, resolved = _rebuilt(run)
    cache = load_cache(real)
    loader = BatchLoader(cache, LoaderConfig(**{k: v for k, v in resolved["loader"].items()
                                                if k in ("streams", "frame_stack", "event_bins", "depth_clip")},
                                             pad=0, kind="obs"))
    idx, observations = _env_observations(real, cache, 1, loader.cfg.event_bins)
    with torch.no_grad():
        trained = m.export_encoder()(loader.frames(np.array(idx)))
    evaluated = _eval_path_features(run / "encoder", observations)
    scale = max(float(trained.abs().max()), 1.0)
    # depth and event frames are stored as float16 in the evaluation's frame stacks: tolerance 1% of the scale
    assert float((trained - evaluated).abs().max()) <= 1e-2 * scale, method
    if method == "curl":  # negative controls: each of these mistakes moves the features far beyond the tolerance
        def off(**kw):
            return float((_eval_path_features(run / "encoder", observations, **kw) - trained).abs().max())

        assert off(alter=lambda s: s.normalisation[DEPTH].update(clip=2 * s.normalisation[DEPTH]["clip"])) > 0.05
        assert off(reverse_stack=True) > 0.05  # frames newest first
        from mmds.finetune import observe

        monkeypatch.setattr(observe, "e2vid", lambda grid: grid)  # event grids without E2VID's normalisation
        assert off() > 0.05
    if method == "a2c":  # the check can fail: without Table 1's Normalize inside, features move far off
        bare = encoders.build("sagan", resolved["streams"], (64, 64))
        bare.load_state_dict(m.export_encoder().state_dict())
        with torch.no_grad():
            assert float((bare.eval()(loader.frames(np.array(idx))) - trained).abs().max()) > 0.1 * scale
        assert encoders.load(run / "encoder").mmds_config["kwargs"]["input_norm"][RGB]["std"] == [0.229, 0.224, 0.225]


def test_every_method_keeps_its_features_apart_on_real_frames(real, tmp_path):
    """No method's exported features collapse (the trainer's feature-spread check on held-out
    episodes), each with its paper's encoder and defaults; 48x48 frames where the encoder allows
    (CPU time), A2C's sagan at 64x64. Before the fixes of issue 12, a2c, ae, ddm and dmr measured
    0.001-0.08 here."""
    small = tmp_path / "ds48"
    collect(CollectConfig(out=str(small), env="dmc:cartpole-swingup", episodes=4, max_steps=24, size=48,
                          modalities=("rgb", "depth", "state"), seed=1))
    spreads = {}
    for method in METHODS:
        s = pretrain(PretrainConfig(method=method, data=str(real if method == "a2c" else small), batch_size=16,
                                    steps=100 if method == "a2c" else 200, frame_stack=1, streams=(RGB, DEPTH),
                                    out=str(tmp_path / method), tensorboard=False, checkpoint_every=1000,
                                    log_every=50))
        fs = s["feature_spread"]
        assert fs["held_out_episodes"] == [3] and fs["frames"] == 24
        spreads[method] = fs["relative"]
    assert all(v >= 0.1 for v in spreads.values()), spreads


def test_collapse_is_reported_and_warned(real, tmp_path):
    from typer.testing import CliRunner

    from mmds.cli.app import app

    # a2c on conv4 at the paper's sagan learning rate: the weights blow up and LayerNorm flattens the features
    r = CliRunner().invoke(app, ["pretrain", "a2c", "--data", str(real), "--encoder", "conv4", "--lr", "0.01",
                                 "--steps", "20", "--batch-size", "16", "--streams", f"{RGB},{DEPTH}",
                                 "--out", str(tmp_path / "c"), "--no-tensorboard"])
    assert r.exit_code == 0, r.output
    s = json.loads((tmp_path / "c" / "summary.json").read_text())
    assert s["feature_spread"]["collapsed"] and s["feature_spread"]["relative"] < 0.1
    assert "collapsed" in r.output and "warning:" in r.output
    assert any("capped at 72" in w for w in s["warnings"])  # the 4096-key queue vs 72 training frames


def test_a2c_is_table_2_with_sagan_settings_and_a_truthful_config(real, tmp_path):
    from torch.nn.utils import parametrize

    from mmds.encoders.sagan import SelfAttention
    from mmds.pretrain.a2c import A2C, A2CConfig

    enc = encoders.build("sagan", {RGB: 3, DEPTH: 1}, (64, 64))
    convs = [mod for mod in enc.modules() if isinstance(mod, torch.nn.Conv2d)]
    assert len(convs) == 5 + 2 * 3  # Table 2's five convolutions, q / k / v of both attention layers
    for conv in convs:  # spectral normalisation on every one, orthogonal initialisation underneath
        assert parametrize.is_parametrized(conv, "weight")
        w = conv.parametrizations.weight.original.detach().flatten(1)
        gram = w @ w.T if w.shape[0] <= w.shape[1] else w.T @ w
        torch.testing.assert_close(gram, torch.eye(len(gram)), atol=1e-4, rtol=0)
    assert sum(isinstance(mod, SelfAttention) for mod in enc.modules()) == 2
    m = A2C(enc, {RGB: 3, DEPTH: 1}, [RGB], A2CConfig(queue_size=64), n_frames=40)
    assert isinstance(m.head_q, torch.nn.Identity) and m.queue.shape == (40, 512) and "capped at 40" in m.notes[0]
    kw = dict(data=str(real), steps=1, batch_size=8, frame_stack=1, tensorboard=False)
    for encoder, no_att, want in (("conv4", False, False), ("sagan", False, True), ("sagan", True, False)):
        run = tmp_path / f"{encoder}{no_att}"
        pretrain(PretrainConfig(method="a2c", encoder=encoder, no_attention=no_att, out=str(run), **kw))
        c = json.loads((run / "config.json").read_text())
        assert c["method_config"]["attention"] is want and c["encoder"] == encoder
        assert c["method_config"]["lr"] == (0.01 if encoder == "sagan" else 1e-3)
    with pytest.raises(MmdsError, match="--no-attention removes sagan's self-attention"):
        pretrain(PretrainConfig(method="a2c", encoder="conv4", no_attention=True, out=str(tmp_path / "x"), **kw))


def test_dmr_contrastive_term_trains_the_co_encoder_from_the_first_step(real):
    """Eq. 13 with cosine similarity: clearly non-zero at initialisation on real frames, with a
    gradient into Phi_c; the typeset dot product saturates (0 loss, no gradient)."""
    from mmds.pretrain.dmr import DMR

    cache = load_cache(real)
    loader = BatchLoader(cache, LoaderConfig(streams=(RGB, EV), frame_stack=3, kind="transition", pad=0, batch_size=32))
    batch = loader.sample()
    streams = {RGB: 9, EV: 15}
    out = {}
    for sim in ("cosine", "dot"):
        cfg = PretrainConfig(method="dmr", options={"similarity": sim, "w_rec": 0.0, "w_transition": 0.0,
                                                     "w_reward": 0.0})
        m, _ = build_method(cfg, streams, [RGB], (64, 64), 1, "cpu")
        assert isinstance(m, DMR)
        loss, metrics = m.loss(batch, torch.Generator())
        loss.backward()
        grad = sum(float(p.grad.norm()) for p in m.co.parameters() if p.grad is not None)
        out[sim] = (metrics["contrastive"], grad)
        assert not any(p.grad is not None and p.grad.abs().sum() > 0
                       for p in list(m.noise.parameters()) + list(m.decoders.parameters()))
    # at initialisation z~ = z (the target is a copy), so the positive is maximal and the loss small,
    # but its gradient into Phi_c is there from the first step (measured: 0.0044 and 0.61)
    assert out["cosine"][0] > 1e-3 and out["cosine"][1] > 0.05, out
    assert out["dot"][0] < 1e-6 and out["dot"][1] < 1e-6, out


def test_dmr_eq13_against_an_explicit_reference():
    """Eq. 13 term by term on a tiny batch: positive f(z^c_t, z~^c_t) in its own denominator, and
    negatives f(z^c_t, h~^i_k) for every modality i and every sample k, from the moving-average keys."""
    from mmds.pretrain.dmr import DMR, DMRConfig

    torch.manual_seed(0)
    streams = {RGB: 3, EV: 2}
    cfg = DMRConfig(w_rec=0.0, w_transition=0.0, w_reward=0.0)
    m = DMR(encoders.build("conv4", streams, (36, 36), fuse=True), cfg, streams=streams, image_size=(36, 36),
            action_dim=1, build=lambda sub, d: encoders.build("conv4", sub, (36, 36)))
    with torch.no_grad():  # moving-average targets that differ from the online encoders
        for p in list(m.co_target.parameters()) + list(m.noise_target.parameters()):
            p.add_(0.05 * torch.randn_like(p))
    obs = {RGB: torch.rand(3, 3, 36, 36), EV: torch.randn(3, 2, 36, 36)}
    batch = {"obs": obs, "next_obs": obs, "action": torch.zeros(3, 1), "reward": torch.zeros(3)}
    got = m.loss(batch, torch.Generator())[1]["contrastive"]
    with torch.no_grad():
        z, zt = m.co(obs), m.co_target(obs)
        keys = [m.noise_target[k.replace(".", "__")]({k: obs[k]})[j] for k in streams for j in range(3)]
        cos = torch.nn.functional.cosine_similarity
        want = 0.0
        for t in range(3):
            pos = torch.exp(cos(z[t], zt[t], dim=0) / 0.1)
            neg = sum(torch.exp(cos(z[t], h, dim=0) / 0.1) for h in keys)
            want += float(-torch.log(pos / (pos + neg))) / 3
    assert got == pytest.approx(want, rel=1e-4)


def test_ddm_mutual_prediction_targets_carry_no_gradient():
    """Eq. 4's target side is without gradient: with F_2 silenced, L_mp reaches modality 2's trunk
    (F_1's input) but not modality 1's (only F_1's target)."""
    from mmds.pretrain.ddm import DDM, DDMConfig

    streams = {RGB: 3, DEPTH: 1}
    torch.manual_seed(0)
    m = DDM(encoders.build("dissected", streams, (40, 40)), DDMConfig(w_tp=0, w_orth=0, w_fp=0, w_r=0), action_dim=1)
    torch.nn.init.zeros_(m.F["observation__images__fixed_depth"][2].weight)  # F_2's output no longer depends on z_bar^1
    obs = {RGB: torch.rand(6, 3, 40, 40), DEPTH: torch.rand(6, 1, 40, 40)}
    m.loss({"obs": obs, "next_obs": obs, "action": torch.rand(6, 1), "reward": torch.rand(6)},
           torch.Generator())[0].backward()
    grads = {k: any(p.grad is not None and p.grad.abs().sum() > 0 for p in t.parameters())
             for k, t in m.encoder.trunks.items()}
    assert grads == {"observation__images__fixed": False, "observation__images__fixed_depth": True}


def test_ddm_encoder_is_appendix_b1():
    from mmds.encoders.dissected import DDMTrunk

    assert DDMTrunk(9, (128, 128)).out_dim == 64 * 6 * 6 and DDMTrunk(9, (84, 84)).out_dim == 64 * 4 * 4
    enc = encoders.build("dissected", {RGB: 9, DEPTH: 3}, (84, 84))
    for part in (enc.consistent, enc.inconsistent):  # two separate branches from the feature maps to 50-d
        branch = part["observation__images__fixed"]
        assert [type(x).__name__ for x in branch] == ["Linear", "LayerNorm"] and branch[0].in_features == 1024
    from mmds.pretrain.ddm import DDM, DDMConfig

    m = DDM(enc, DDMConfig(), action_dim=2)
    for h in (*m.F.values(), *m.G.values(), *m.P.values(), m.R):  # two FC layers, ReLU after the first
        assert [type(x).__name__ for x in h] == ["Linear", "ReLU", "Linear"]
    with pytest.raises(MmdsError, match="at least 33x33"):
        encoders.build("dissected", {RGB: 3, DEPTH: 1}, (32, 32))


def test_ddm_features_stay_spread_over_a_few_hundred_steps(real, tmp_path):
    """The per-dimension std of z_bar and z_hat across a training batch stays well above zero."""
    pretrain(PretrainConfig(method="ddm", data=str(real), steps=300, batch_size=32, frame_stack=1,
                            streams=(RGB, DEPTH), out=str(tmp_path / "ddm"), tensorboard=False,
                            checkpoint_every=1000, log_every=100))
    m, _ = _rebuilt(tmp_path / "ddm")
    loader = BatchLoader(load_cache(real), LoaderConfig(streams=(RGB, DEPTH), frame_stack=1, kind="transition",
                                                        pad=0, batch_size=64, mask_ratio=0.2))
    with torch.no_grad():
        zb, zh = m.encoder.parts(loader.sample()["obs"])
    for k in (RGB, DEPTH):
        assert float(zb[k].std(0).mean()) > 0.05 and float(zh[k].std(0).mean()) > 0.05, k


def test_ddm_masking_one_stream_per_frame(real):
    """Table A4: independently at every time step one random stream loses a random 20% rectangle;
    a frame that o_t and o_t+1 share keeps its mask."""
    cache = load_cache(real)
    loader = BatchLoader(cache, LoaderConfig(streams=(RGB, DEPTH), frame_stack=3, kind="transition", pad=0,
                                             batch_size=64, mask_ratio=0.2, seed=3))
    b = loader.sample()
    plain = loader.frames(b["index"].numpy())
    zeroed = {k: (b["obs"][k] == 0) & (plain[k] != 0) for k in (RGB, DEPTH)}  # pixels the mask set to 0
    rgb = zeroed[RGB].view(64, 3, 3, 64, 64).any(2)  # (B, frame, H, W)
    depth = zeroed[DEPTH].view(64, 3, 64, 64)
    area = (rgb | depth).flatten(2).float().mean(2)
    assert float(area.mean()) == pytest.approx(0.2, abs=0.03)  # 20% of one stream per frame
    assert not (rgb.flatten(2).any(2) & depth.flatten(2).any(2)).any()  # never both streams of a frame
    streams_hit = rgb.flatten(2).any(2).float()
    assert 0.3 < float(streams_hit.mean()) < 0.7  # the stream is random
    torch.testing.assert_close(b["next_obs"][RGB][:, :6], b["obs"][RGB][:, 3:])  # shared frames, same masks
    masks = rgb | depth  # independently at every time step: the frames of one stack differ in their masks
    assert (masks[:, 0] != masks[:, 1]).flatten(1).any(1).float().mean() > 0.9
