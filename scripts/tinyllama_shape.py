#!/usr/bin/env python3
"""Writes a GGUF model with TinyLlama-1.1B's exact shape and random Q4_0 weights.

Why: no registry ships TinyLlama's weights, and the latency of a transformer
depends on its shape, not on what its weights say (../shared/docs/field-notes.md).
Shape (TinyLlama-1.1B-Chat-v1.0): llama architecture, 22 layers, hidden 2048,
32 attention heads of which 4 key/value heads (grouped-query attention), FFN
5632, vocabulary 32 000 (the Llama-2 SentencePiece vocabulary, copied from
llama.cpp's `ggml-vocab-llama-spm.gguf`), context 2048, RoPE base 10 000,
RMS-norm epsilon 1e-5, TinyLlama-chat's (zephyr) chat template. Every 2-D
weight is Q4_0 (32 weights per 18-byte block: an f16 scale and 16 bytes of
4-bit values), the norms f32 ones. The answers are noise; only the timing means
anything. Never commit the output (models/ is git-ignored).

Usage: tinyllama_shape.py --vocab ggml-vocab-llama-spm.gguf --out FILE [--seed N]
Called by scripts/make-tinyllama-shape.sh (`make bench-llm`).
"""
import argparse

import numpy as np
from gguf import GGUFReader, GGUFWriter, GGMLQuantizationType

LAYERS, HIDDEN, HEADS, KV_HEADS, FFN, VOCAB, CONTEXT = 22, 2048, 32, 4, 5632, 32000, 2048
HEAD_DIM = HIDDEN // HEADS
QK = 32  # weights per Q4_0 block
BLOCK_BYTES = 18

ZEPHYR = (
    "{% for message in messages %}\n{% if message['role'] == 'user' %}\n"
    "{{ '<|user|>\n' + message['content'] + eos_token }}\n"
    "{% elif message['role'] == 'system' %}\n{{ '<|system|>\n' + message['content'] + eos_token }}\n"
    "{% elif message['role'] == 'assistant' %}\n{{ '<|assistant|>\n'  + message['content'] + eos_token }}\n"
    "{% endif %}\n{% if loop.last and add_generation_prompt %}\n{{ '<|assistant|>' }}\n{% endif %}\n"
    "{% endfor %}"
)


def q4_0(rng: np.random.Generator, rows: int, cols: int) -> np.ndarray:
    """Random Q4_0 bytes of a rows × cols weight (scale ~ 1/sqrt(cols), so
    activations keep their size through the layers)."""
    assert cols % QK == 0
    blocks = rows * (cols // QK)
    out = np.empty((blocks, BLOCK_BYTES), dtype=np.uint8)
    scale = np.float16(1.0 / (4.0 * np.sqrt(cols)))
    out[:, 0:2] = np.frombuffer(scale.tobytes(), dtype=np.uint8)
    out[:, 2:] = rng.integers(0, 256, size=(blocks, 16), dtype=np.uint8)
    return out.reshape(rows, (cols // QK) * BLOCK_BYTES)


def copy_vocab(reader: GGUFReader, w: GGUFWriter) -> None:
    f = reader.fields

    def strings(name):
        field = f[name]
        return [bytes(field.parts[i]).decode("utf-8") for i in field.data]

    def numbers(name):
        field = f[name]
        return [field.parts[i][0].item() for i in field.data]

    def scalar(name):
        field = f[name]
        return field.parts[field.data[0]][0].item()

    tokens = strings("tokenizer.ggml.tokens")
    assert len(tokens) == VOCAB, len(tokens)
    w.add_tokenizer_model(bytes(f["tokenizer.ggml.model"].parts[f["tokenizer.ggml.model"].data[0]]).decode())
    w.add_token_list(tokens)
    w.add_token_scores(numbers("tokenizer.ggml.scores"))
    w.add_token_types(numbers("tokenizer.ggml.token_type"))
    w.add_bos_token_id(scalar("tokenizer.ggml.bos_token_id"))
    w.add_eos_token_id(scalar("tokenizer.ggml.eos_token_id"))
    w.add_unk_token_id(scalar("tokenizer.ggml.unknown_token_id"))
    w.add_chat_template(ZEPHYR)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vocab", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    rng = np.random.default_rng(a.seed)

    w = GGUFWriter(a.out, "llama")
    w.add_name("tinyllama-shape (random weights)")
    w.add_context_length(CONTEXT)
    w.add_embedding_length(HIDDEN)
    w.add_block_count(LAYERS)
    w.add_feed_forward_length(FFN)
    w.add_head_count(HEADS)
    w.add_head_count_kv(KV_HEADS)
    w.add_rope_dimension_count(HEAD_DIM)
    w.add_rope_freq_base(10000.0)
    w.add_layer_norm_rms_eps(1e-5)
    w.add_file_type(GGMLQuantizationType.Q4_0)
    w.add_vocab_size(VOCAB)
    copy_vocab(GGUFReader(a.vocab), w)

    ones = np.ones(HIDDEN, dtype=np.float32)
    w.add_tensor("token_embd.weight", q4_0(rng, VOCAB, HIDDEN), raw_dtype=GGMLQuantizationType.Q4_0)
    for i in range(LAYERS):
        b = f"blk.{i}"
        w.add_tensor(f"{b}.attn_norm.weight", ones)
        w.add_tensor(f"{b}.attn_q.weight", q4_0(rng, HIDDEN, HIDDEN), raw_dtype=GGMLQuantizationType.Q4_0)
        kv = KV_HEADS * HEAD_DIM
        w.add_tensor(f"{b}.attn_k.weight", q4_0(rng, kv, HIDDEN), raw_dtype=GGMLQuantizationType.Q4_0)
        w.add_tensor(f"{b}.attn_v.weight", q4_0(rng, kv, HIDDEN), raw_dtype=GGMLQuantizationType.Q4_0)
        w.add_tensor(f"{b}.attn_output.weight", q4_0(rng, HIDDEN, HIDDEN), raw_dtype=GGMLQuantizationType.Q4_0)
        w.add_tensor(f"{b}.ffn_norm.weight", ones)
        w.add_tensor(f"{b}.ffn_gate.weight", q4_0(rng, FFN, HIDDEN), raw_dtype=GGMLQuantizationType.Q4_0)
        w.add_tensor(f"{b}.ffn_up.weight", q4_0(rng, FFN, HIDDEN), raw_dtype=GGMLQuantizationType.Q4_0)
        w.add_tensor(f"{b}.ffn_down.weight", q4_0(rng, HIDDEN, FFN), raw_dtype=GGMLQuantizationType.Q4_0)
    w.add_tensor("output_norm.weight", ones)
    w.add_tensor("output.weight", q4_0(rng, VOCAB, HIDDEN), raw_dtype=GGMLQuantizationType.Q4_0)

    w.write_header_to_file()
    w.write_kv_data_to_file()
    w.write_tensors_to_file()
    w.close()


if __name__ == "__main__":
    main()
