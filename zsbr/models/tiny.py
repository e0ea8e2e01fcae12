"""Random-weight CLIP, OWL-ViT and OWLv2 that load offline through `from_pretrained`.

"tiny" models exist so tests and the offline demo run the real code paths; "base" models have
the real architectures' sizes (B/32 at 768 px, OWLv2 B/16 at 960, CLIP B/32 at 224) so the
benchmark measures real speed. Their scores mean nothing: each directory gets a marker file,
so the `models` table records them as is_tiny_random.

The tokenizer is CLIP's BPE with a byte-level vocabulary and no merges: every character is a
token. Ids: the 256 byte symbols (so "!", OWL's pad token, is id 0), the same with "</w>",
then <|startoftext|> and <|endoftext|> last, because OWL pools its text at the highest id.
"""

from __future__ import annotations

from pathlib import Path

from zsbr.models.families import CLIPS, DETECTORS

TINY_MARKER = "ZSBR_TINY_RANDOM"
FAMILIES = (*CLIPS, *DETECTORS)  # clip, owlvit, owlv2: the order seeds each family's weights
SIZES = ("tiny", "base")

_BOS, _EOS = "<|startoftext|>", "<|endoftext|>"
_TEXT_POSITIONS = 64  # byte-level tokens are single characters: prompts need room
_TINY_DIM = 32  # OWL compares text hidden states with class embeddings: text hidden = projection
_BASE_DIM = 512
# (image_size, patch_size) per family and size; "base" is what the real checkpoints use.
_VISION = {
    "tiny": {"clip": (32, 8), "owlvit": (96, 16), "owlv2": (96, 16)},
    "base": {"clip": (224, 32), "owlvit": (768, 32), "owlv2": (960, 16)},
}


def _vocab() -> dict[str, int]:
    from transformers.convert_slow_tokenizer import bytes_to_unicode

    symbols = list(bytes_to_unicode().values())
    tokens = symbols + [s + "</w>" for s in symbols] + [_BOS, _EOS]
    return {token: i for i, token in enumerate(tokens)}


def _tokenizer(pad_token: str):
    from transformers import CLIPTokenizer

    return CLIPTokenizer(vocab=_vocab(), merges=[], pad_token=pad_token, model_max_length=_TEXT_POSITIONS)


def _configs(size: str, family: str) -> tuple[dict, dict, int]:
    """(text config, vision config, projection dim); "base" keeps transformers' default widths."""
    vocab_size = len(_vocab())
    ids = dict(vocab_size=vocab_size, bos_token_id=vocab_size - 2, eos_token_id=vocab_size - 1, pad_token_id=0)
    text = dict(ids, max_position_embeddings=_TEXT_POSITIONS)
    image_size, patch_size = _VISION[size][family]
    vision = dict(image_size=image_size, patch_size=patch_size)
    if size == "base":
        return dict(text, hidden_size=_BASE_DIM), vision, _BASE_DIM
    layers = dict(intermediate_size=64, num_hidden_layers=2, num_attention_heads=4)
    return dict(text, hidden_size=_TINY_DIM, **layers), dict(vision, hidden_size=48, **layers), _TINY_DIM


def _build(family: str, size: str = "tiny"):
    """(model, processor) for one family, with fixed seeds so the weights are reproducible."""
    import torch
    import transformers as tf

    if family not in FAMILIES or size not in SIZES:
        raise ValueError(f"unknown random model {family!r} of size {size!r}")
    torch.manual_seed(FAMILIES.index(family))
    text, vision, dim = _configs(size, family)
    pixels = vision["image_size"]
    square = {"height": pixels, "width": pixels}
    if family == "clip":
        model = tf.CLIPModel(tf.CLIPConfig(text_config=text, vision_config=vision, projection_dim=dim))
        image_processor = tf.CLIPImageProcessor(size={"shortest_edge": pixels}, crop_size=square)
        processor = tf.CLIPProcessor(image_processor=image_processor, tokenizer=_tokenizer(_EOS))
    elif family == "owlvit":
        model = tf.OwlViTForObjectDetection(tf.OwlViTConfig(text_config=text, vision_config=vision, projection_dim=dim))
        image_processor = tf.OwlViTImageProcessor(size=square, crop_size=square)
        processor = tf.OwlViTProcessor(image_processor=image_processor, tokenizer=_tokenizer("!"))
    else:
        model = tf.Owlv2ForObjectDetection(tf.Owlv2Config(text_config=text, vision_config=vision, projection_dim=dim))
        processor = tf.Owlv2Processor(image_processor=tf.Owlv2ImageProcessor(size=square), tokenizer=_tokenizer("!"))
    return model.eval(), processor


def write_tiny_models(out: str | Path) -> dict[str, Path]:
    """Write tiny clip/, owlvit/ and owlv2/ under `out`; returns family -> directory."""
    return write_random_models(out, "tiny", FAMILIES)


def write_random_models(out: str | Path, size: str, families=FAMILIES) -> dict[str, Path]:
    """Write random-weight models of `size` (tiny | base) under out/<family>/."""
    out = Path(out)
    written = {}
    for family in families:
        model, processor = _build(family, size)
        target = out / family
        model.save_pretrained(target)
        processor.save_pretrained(target)
        (target / TINY_MARKER).write_text(f"{size} random weights written by zsbr: scores mean nothing\n")
        written[family] = target
    return written
