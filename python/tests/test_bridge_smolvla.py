"""The SmolVLA generalist server on a tiny randomly initialised SmolVLA built offline (no weights, no hub).

Skipped unless lerobot (with SmolVLA) and torch import. Builds: a tiny SmolVLM backbone config + processor
(word-level tokenizer with SmolVLM's special image tokens) in a temp dir, a SmolVLAPolicy on it with LIBERO's
shapes (two cameras, 8-D state, 7-D action), saved with its processors as a local checkpoint; then serves it
and checks Encode (prefix L × d, finite, cached) and Propose (H × 7 chunk, finite, prefix reused).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "python" / "routerlt_bridge"))

os.environ.setdefault("HF_HUB_OFFLINE", "1")

torch = pytest.importorskip("torch")
pytest.importorskip("lerobot.policies.smolvla.modeling_smolvla")

SIZE = 32


def build_tiny_checkpoint(root: Path) -> Path:
    from tokenizers import Tokenizer, models, pre_tokenizers  # noqa: PLC0415
    from transformers import (  # noqa: PLC0415
        PreTrainedTokenizerFast,
        SmolVLMConfig,
        SmolVLMImageProcessor,
        SmolVLMProcessor,
        SmolVLMVideoProcessor,
    )

    from lerobot.configs.types import FeatureType, PolicyFeature  # noqa: PLC0415
    from lerobot.policies.factory import make_pre_post_processors  # noqa: PLC0415
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig  # noqa: PLC0415
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy  # noqa: PLC0415

    vlm = root / "tiny-smolvlm"
    special = ["<pad>", "<unk>", "<image>", "<fake_token_around_image>", "<global-img>", "<end_of_utterance>",
               "<row_1_col_1>"]
    words = "pick up the alphabet soup cream cheese salad dressing bbq sauce ketchup tomato butter milk chocolate " \
            "pudding orange juice and place it in basket \n".split(" ")
    vocab = {w: i for i, w in enumerate(special + sorted(set(words)))}
    tk = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    tk.pre_tokenizer = pre_tokenizers.Whitespace()
    tok = PreTrainedTokenizerFast(
        tokenizer_object=tk, pad_token="<pad>", unk_token="<unk>",
        extra_special_tokens={"image_token": "<image>", "fake_image_token": "<fake_token_around_image>",
                              "global_image_token": "<global-img>", "end_of_utterance_token": "<end_of_utterance>"},
    )
    n = len(vocab)
    cfg = SmolVLMConfig(
        text_config=dict(model_type="llama", vocab_size=n, hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                         num_attention_heads=4, num_key_value_heads=2, head_dim=16, max_position_embeddings=512),
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                           image_size=SIZE, patch_size=8),
        scale_factor=2, image_token_id=vocab["<image>"], vocab_size=n,
    )
    cfg.save_pretrained(vlm)
    proc = SmolVLMProcessor(
        image_processor=SmolVLMImageProcessor(size={"longest_edge": SIZE}, max_image_size={"longest_edge": SIZE}),
        tokenizer=tok, video_processor=SmolVLMVideoProcessor(), image_seq_len=4,
    )
    proc.save_pretrained(vlm)

    pcfg = SmolVLAConfig(
        vlm_model_name=str(vlm), load_vlm_weights=False, chunk_size=8, n_action_steps=8, num_steps=3,
        resize_imgs_with_padding=(SIZE, SIZE), tokenizer_max_length=12, num_vlm_layers=2, num_expert_layers=2,
        device="cpu",
        input_features={
            "observation.images.image": PolicyFeature(type=FeatureType.VISUAL, shape=(3, SIZE, SIZE)),
            "observation.images.image2": PolicyFeature(type=FeatureType.VISUAL, shape=(3, SIZE, SIZE)),
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(8,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))},
    )
    torch.manual_seed(0)
    policy = SmolVLAPolicy(pcfg)
    ckpt = root / "ckpt"
    policy.save_pretrained(ckpt)
    stats = {"observation.state": {"mean": np.zeros(8), "std": np.ones(8)},
             "action": {"mean": np.zeros(7), "std": np.ones(7)}}
    pre, post = make_pre_post_processors(pcfg, dataset_stats=stats)
    pre.save_pretrained(ckpt)
    post.save_pretrained(ckpt)
    return ckpt


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    try:
        return build_tiny_checkpoint(tmp_path_factory.mktemp("smolvla"))
    except Exception as e:  # noqa: BLE001 — an offline build depends on transformers internals; say why
        pytest.skip(f"cannot build a tiny SmolVLA offline with this lerobot/transformers: {type(e).__name__}: {e}")


def test_encode_and_propose_on_a_tiny_random_smolvla(tiny):
    import grpc  # noqa: PLC0415

    from routerlt_bridge import PROTOCOL_VERSION  # noqa: PLC0415
    from routerlt_bridge._proto import bridge_pb2 as pb  # noqa: PLC0415
    from routerlt_bridge._proto import bridge_pb2_grpc as pbg  # noqa: PLC0415
    from routerlt_bridge.smolvla import load_smolvla, serve_generalist  # noqa: PLC0415
    from routerlt_bridge.wire import Obs, obs_to_pb  # noqa: PLC0415

    g = load_smolvla(str(tiny), "agentview=observation.images.image,eye_in_hand=observation.images.image2", SIZE)
    server, port = serve_generalist(g, "127.0.0.1:0")
    try:
        stub = pbg.GeneralistServiceStub(grpc.insecure_channel(f"127.0.0.1:{port}"))
        spec = stub.Spec(pb.SpecRequest(protocol_version=PROTOCOL_VERSION)).spec
        assert (spec.horizon, spec.action_dim, spec.state_dim, spec.prefix_dim) == (8, 7, 8, 64)
        rng = np.random.default_rng(0)
        img = lambda: rng.integers(0, 255, (SIZE, SIZE, 3), dtype=np.uint8)  # noqa: E731
        obs = obs_to_pb(Obs(0, [("agentview", img()), ("eye_in_hand", img())], np.zeros(8, np.float32),
                            "pick up the butter and place it in the basket"))
        stub.Reset(pb.GeneralistResetRequest(seed=1))
        e = stub.Encode(pb.EncodeRequest(observation=obs))
        prefix = np.asarray(e.prefix.data).reshape(e.prefix.len, e.prefix.dim)
        assert e.prefix.dim == 64 and 1 < e.prefix.len <= spec.max_prefix_len and np.all(np.isfinite(prefix))
        p = stub.Propose(pb.ProposeRequest(observation=obs, cache_key=e.cache_key))
        assert p.prefix_reused and (p.horizon, p.action_dim) == (8, 7)
        assert np.all(np.isfinite(p.actions))
        # Without a key the server recomputes the prefix, and can return it.
        q = stub.Propose(pb.ProposeRequest(observation=obs, return_prefix=True))
        assert not q.prefix_reused and q.prefix.len == e.prefix.len
        np.testing.assert_allclose(np.asarray(q.prefix.data).reshape(q.prefix.len, -1), prefix, atol=1e-4)
        with pytest.raises(grpc.RpcError) as err:
            stub.Encode(pb.EncodeRequest(observation=pb.Observation(proprio=[0.0] * 8)))
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "observation.images" in err.value.details()
    finally:
        server.stop(0)
