"""Split-K attention of pi0.5's action expert: queries over ``[prefix cache, suffix]`` keys, no concatenation.

Two launches, or one. ``expert_attention_partial_kernel`` runs an online softmax over one key range (a split)
for a tile of rows and writes the split's running max ``m``, sum ``l`` and unnormalized output ``acc``;
``expert_attention_combine_kernel`` rescales the splits to a common max and writes the normalized output. With
one split (``DIRECT``) the partial kernel normalizes and writes the output itself.
Splitting the keys gives enough programs to fill the GPU at B = 1 (50 queries, one kv head), and the fixed
order of the combine keeps the result independent of scheduling (no atomics).

Rows. The GQA group and the queries of one kv head are one axis: for kv head ``hk``, row ``r`` in
``[0, G*S)`` (``G = H // Hkv``) is head ``hk*G + r // S``, query ``r % S``. All G heads of a kv head share
its keys, so one key tile serves ``BLOCK_M`` rows of several heads. The partial buffers index rows globally:
``row = (b*Hkv + hk) * G*S + r``.

Keys. Key ``j`` of the virtual concatenation is ``prefix_key[j]`` for ``j < P`` and ``key[j - P]`` for
``P <= j < P + Sk``; ``j >= P + Sk`` is padding of the last tile (score -inf).
"""

from __future__ import annotations

import triton
import triton.language as tl


@triton.jit
def expert_attention_partial_kernel(
    q_ptr, stride_qb, stride_qh, stride_qs,
    pk_ptr, stride_pkb, stride_pkh, stride_pks,
    pv_ptr, stride_pvb, stride_pvh, stride_pvs,
    k_ptr, stride_kb, stride_kh, stride_ks,
    v_ptr, stride_vb, stride_vh, stride_vs,
    mask_ptr, stride_mb, stride_mh, stride_ms,
    m_ptr, l_ptr, acc_ptr,
    out_ptr, stride_ob, stride_os, stride_oh,
    Hkv, G, S, P, Sk, keys_per_split, total_rows, scaling,
    HAS_MASK: tl.constexpr, HEAD_DIM: tl.constexpr, BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr,
    DIRECT: tl.constexpr, BLOCK_DV: tl.constexpr,
):
    """One ``[BLOCK_M]`` row tile of one kv head over the keys of one split, for ``BLOCK_DV`` of the value's
    ``HEAD_DIM`` columns. Grid ``(m_blocks, splits, B*Hkv*(HEAD_DIM // BLOCK_DV))``.

    Pointers / arguments (strides in elements; the last dim of every tensor has stride 1):
      q_ptr               query [B, H, S, HEAD_DIM]; stride_qb/qh/qs
      pk_ptr, pv_ptr      prefix_key, prefix_value [B, Hkv, P, HEAD_DIM]; stride_pkb/pkh/pks, stride_pvb/pvh/pvs
      k_ptr, v_ptr        key, value [B, Hkv, Sk, HEAD_DIM]; stride_kb/kh/ks, stride_vb/vh/vs
      mask_ptr            additive mask [B, 1 or H, S, P + Sk] (float32 or the query dtype, read as float32;
                          read only when HAS_MASK); stride_mb, stride_mh (0 when broadcast over heads), stride_ms
      m_ptr, l_ptr        float32 [splits, total_rows]: the split's row max and sum of exp(score - max)
      acc_ptr             float32 [splits, total_rows, HEAD_DIM]: sum of exp(score - max) * value
      out_ptr             output [B, S, H, HEAD_DIM] in the query dtype (written only when DIRECT);
                          stride_ob, stride_os, stride_oh
      Hkv, G, S, P, Sk    kv heads, heads per kv head, queries, prefix keys, suffix keys
      keys_per_split      keys of one split, a multiple of BLOCK_N (the last split may hold fewer)
      total_rows          B * Hkv * G * S
      scaling             multiplies the scores after their rounding to the input dtype
    Constexprs: HAS_MASK, HEAD_DIM (a power of two >= 16), BLOCK_M (rows per tile), BLOCK_N (keys per tile);
    both blocks powers of two >= 16 (tl.dot's minimum). DIRECT: one split holds every key, so the program
    normalizes and writes the output itself (no partials, no combine launch; m / l / acc are not touched).
    BLOCK_DV: value columns per program (a power of two dividing HEAD_DIM): below HEAD_DIM, the programs of one
    row tile split the ``[BLOCK_M, HEAD_DIM]`` float32 accumulator between them (each recomputes the same
    scores, cheap next to the value product) for fewer registers a program and more programs; the one with the
    first columns writes m / l.
    """
    pid_m = tl.program_id(0)
    split = tl.program_id(1)
    bh = tl.program_id(2) // (HEAD_DIM // BLOCK_DV)
    dv = tl.program_id(2) % (HEAD_DIM // BLOCK_DV)
    b = bh // Hkv
    hk = bh % Hkv

    r = pid_m * BLOCK_M + tl.arange(0, BLOCK_M)
    row_ok = r < G * S
    head = hk * G + r // S
    sq = r % S
    d = tl.arange(0, HEAD_DIM)
    dcols = dv * BLOCK_DV + tl.arange(0, BLOCK_DV)  # this program's value / output columns

    b64 = b.to(tl.int64)
    q_rows = q_ptr + b64 * stride_qb + head.to(tl.int64) * stride_qh + sq.to(tl.int64) * stride_qs
    q = tl.load(q_rows[:, None] + d[None, :], mask=row_ok[:, None], other=0.0)
    pk_base = pk_ptr + b64 * stride_pkb + hk.to(tl.int64) * stride_pkh
    pv_base = pv_ptr + b64 * stride_pvb + hk.to(tl.int64) * stride_pvh
    k_base = k_ptr + b64 * stride_kb + hk.to(tl.int64) * stride_kh
    v_base = v_ptr + b64 * stride_vb + hk.to(tl.int64) * stride_vh
    if HAS_MASK:
        mask_rows = mask_ptr + b64 * stride_mb + head.to(tl.int64) * stride_mh + sq.to(tl.int64) * stride_ms

    m_i = tl.full((BLOCK_M,), float("-inf"), dtype=tl.float32)
    l_i = tl.zeros((BLOCK_M,), dtype=tl.float32)
    acc = tl.zeros((BLOCK_M, BLOCK_DV), dtype=tl.float32)

    L = P + Sk
    start = split * keys_per_split
    end = tl.minimum(start + keys_per_split, L)
    for n0 in range(start, end, BLOCK_N):
        j = n0 + tl.arange(0, BLOCK_N)
        in_prefix = j < P
        in_suffix = (j >= P) & (j < L)
        col_ok = j < L
        # the two sources are disjoint masked loads: each element comes from exactly one of them
        kt = tl.where(
            in_prefix[None, :],
            tl.load(pk_base + j[None, :].to(tl.int64) * stride_pks + d[:, None], mask=in_prefix[None, :], other=0.0),
            tl.load(k_base + (j - P)[None, :].to(tl.int64) * stride_ks + d[:, None], mask=in_suffix[None, :],
                    other=0.0),
        )
        # "ieee": float32 inputs must not be rounded to tf32 (eager's matmul is full float32); no-op for bf16
        s = tl.dot(q, kt, input_precision="ieee")
        # eager's matmul returns the input dtype: round the scores there before scaling
        s = s.to(q.dtype).to(tl.float32) * scaling
        if HAS_MASK:
            s += tl.load(mask_rows[:, None] + j[None, :], mask=row_ok[:, None] & col_ok[None, :],
                         other=0.0).to(tl.float32)
        s = tl.where(col_ok[None, :], s, float("-inf"))

        m_new = tl.maximum(m_i, tl.max(s, axis=1))
        # a row with every column -inf so far: subtract 0 instead of -inf, so exp gives 0, not NaN
        m_safe = tl.where(m_new == float("-inf"), 0.0, m_new)
        alpha = tl.exp(m_i - m_safe)
        p = tl.exp(s - m_safe[:, None])
        l_i = l_i * alpha + tl.sum(p, axis=1)

        vt = tl.where(
            in_prefix[:, None],
            tl.load(pv_base + j[:, None].to(tl.int64) * stride_pvs + dcols[None, :], mask=in_prefix[:, None],
                    other=0.0),
            tl.load(v_base + (j - P)[:, None].to(tl.int64) * stride_vs + dcols[None, :], mask=in_suffix[:, None],
                    other=0.0),
        )
        acc = acc * alpha[:, None] + tl.dot(p.to(vt.dtype), vt, input_precision="ieee")
        m_i = m_new

    if DIRECT:
        # as the combine does for one split: a row -inf everywhere is 0 / 0 = NaN, like eager's softmax
        o = acc / l_i[:, None]
        out_rows = out_ptr + b64 * stride_ob + sq.to(tl.int64) * stride_os + head.to(tl.int64) * stride_oh
        tl.store(out_rows[:, None] + dcols[None, :], o.to(out_ptr.dtype.element_ty), mask=row_ok[:, None])
        return
    row = bh.to(tl.int64) * G * S + r
    out_row = split.to(tl.int64) * total_rows + row
    tl.store(m_ptr + out_row, m_i, mask=row_ok & (dv == 0))
    tl.store(l_ptr + out_row, l_i, mask=row_ok & (dv == 0))
    tl.store(acc_ptr + out_row[:, None] * HEAD_DIM + dcols[None, :], acc, mask=row_ok[:, None])


@triton.jit
def expert_attention_combine_kernel(
    m_ptr, l_ptr, acc_ptr,
    out_ptr, stride_ob, stride_os, stride_oh,
    Hkv, G, S, splits, total_rows,
    HEAD_DIM: tl.constexpr, BLOCK_R: tl.constexpr,
):
    """Merge the splits of ``BLOCK_R`` rows into the output. Grid ``(cdiv(total_rows, BLOCK_R),)``.

    Pointers / arguments (strides in elements):
      m_ptr, l_ptr        float32 [splits, total_rows] (see the partial kernel)
      acc_ptr             float32 [splits, total_rows, HEAD_DIM]
      out_ptr             output [B, S, H, HEAD_DIM] in the query dtype, last dim stride 1;
                          stride_ob, stride_os, stride_oh
      Hkv, G, S           kv heads, heads per kv head, queries (to map a row back to its batch, head, query)
      splits, total_rows  number of splits; B * Hkv * G * S
    Constexprs: HEAD_DIM (a power of two), BLOCK_R (rows per program, a power of two).

    A split whose row max is -inf (all its columns masked out) gets weight 0. A row that is -inf in every
    split (a mask of -inf over all its keys) ends as 0 / 0 = NaN, as eager's softmax does.
    """
    row = tl.program_id(0).to(tl.int64) * BLOCK_R + tl.arange(0, BLOCK_R)
    row_ok = row < total_rows
    d = tl.arange(0, HEAD_DIM)

    m_all = tl.full((BLOCK_R,), float("-inf"), dtype=tl.float32)
    for sp in range(splits):
        m_all = tl.maximum(m_all, tl.load(m_ptr + sp * total_rows + row, mask=row_ok, other=float("-inf")))
    # -inf - -inf would be NaN: measure from 0 where every split is -inf (their weights are 0 either way)
    m_all = tl.where(m_all == float("-inf"), 0.0, m_all)
    l_all = tl.zeros((BLOCK_R,), dtype=tl.float32)
    o = tl.zeros((BLOCK_R, HEAD_DIM), dtype=tl.float32)
    for sp in range(splits):
        part = sp * total_rows + row
        w = tl.exp(tl.load(m_ptr + part, mask=row_ok, other=float("-inf")) - m_all)
        l_all += tl.load(l_ptr + part, mask=row_ok, other=0.0) * w
        o += tl.load(acc_ptr + part[:, None] * HEAD_DIM + d[None, :], mask=row_ok[:, None], other=0.0) * w[:, None]
    o = o / tl.where(row_ok, l_all, 1.0)[:, None]  # padding rows: no 0 / 0

    bh = row // (G * S)
    r = row % (G * S)
    b = bh // Hkv
    head = (bh % Hkv) * G + r // S
    sq = r % S
    out_rows = out_ptr + b * stride_ob + sq * stride_os + head * stride_oh
    tl.store(out_rows[:, None] + d[None, :], o.to(out_ptr.dtype.element_ty), mask=row_ok[:, None])
