"""Fused Triton kernel of every deterministic preset: one launch per ``select`` call.

Grid ``(B*V, S)``. Program ``(p, c)`` (``p = b*V + v``) first streams query chunk ``c`` of view ``v``:
head average, per-query variance and the head-averaged rows (semantic presets) or per-token partial sums
(FastV), written to workspaces. It then bumps the view's arrival counter; the program that arrives last
for ``p`` (so exactly one per view, whatever the scheduling) finishes the view: top-m query selection by
radix threshold (stopping early once the threshold is pinned), token scores from the selected
head-averaged rows (a gather of m rows, mostly from L2, instead of re-reading m*H rows of attention), region
weights, the whole allocation of SPEC step 3, intra-region picks by lookup in the precomputed order tables,
and the sorted compaction into the output. It resets its counter to 0 (a plain store), so the counter buffer is
reusable by the next launch and by CUDA-graph replays without a memset.

Pointers / arguments:
  attn_ptr            attention [B, H, Tq, V*T] (any float dtype, any strides; 3-D input has stride_h 0, H 1)
  stride_b/h/q/t      its strides in elements
  mask_ptr            query mask [B, Tq] as uint8 (read only when HAS_MASK), strides stride_mb, stride_mq
  tables_ptr          int32 [8, T] layout tables: region, center_rank, corner_rank, local, capacity of the
                      token's region, seed local index of the token's region, global center-FPS rank; then
                      row 7: capacity of region r at entry r (r < M)
  qkeep_ptr           int32 [Tq + 1]: m(n), queries kept out of n valid
  nu_ptr              float32 [B*V, Tq] variance workspace (semantic presets)
  sel_ptr             int32 [B*V, Tq] ids of the chosen queries, compacted (semantic presets)
  a_ptr               float32 [B*V, Tq, T] head-averaged rows (semantic presets)
  part_ptr            float32 [B*V, S, T] FastV partial column sums
  score_ptr           float32 [B*V, T] token-score scratch (region presets)
  rank_ptr            int32 [B*V, T] rank scratch (region_semantic)
  budget_ptr          int32 [B*V, M] per-region budget scratch (region presets, unless BUDGET_IN_REGISTERS)
  counter_ptr         int32 [>= B*V], zero between launches
  out_ptr             int64 [B, V*keep] output
  H, Tq, T, V, keep, M, S, QC   sizes; QC queries per chunk (a multiple of BLOCK_Q)
  head_scale          2^-ceil(log2 H): each head is scaled by it before the head sum, so that the sum of any
                      finite float32 heads cannot overflow (a power of two: the head mean keeps its bits)
Constexprs: SCORES, ALLOCATION, WITHIN, SEED (the preset's record fields as ints, see ``presets.Preset`` and
``launch.kernel_switches``), HAS_MASK, BLOCK_T >= T, BLOCK_H (heads per
tile), BLOCK_Q (query rows per tile), BLOCK_TQ >= Tq, BLOCK_M >= M, BLOCK_SEL (chosen rows per gather
tile), CHUNK (tokens per rank tile of region_semantic), REGION_CHUNK (tokens per region-sum tile),
RADIX_BITS_Q / RADIX_BITS_T (bits per radix-select pass over queries / tokens), UNROLL_HEADS (phase 1 sums
heads as BLOCK_H unrolled 2-D loads instead of one [BLOCK_Q, BLOCK_H, BLOCK_T] tile reduced over its head
axis: the same bytes in flight, other register allocation; the tune step measures which is faster).
"""

from __future__ import annotations

import triton
import triton.language as tl

from ..presets import Allocation, Scores, Seed, Within

# the values of the preset record's fields, as the kernel compares its constexpr switches against them
SCORES_NONE = tl.constexpr(Scores.NONE.value)
SCORES_SEMANTIC = tl.constexpr(Scores.SEMANTIC.value)
SCORES_ALL_QUERIES = tl.constexpr(Scores.ALL_QUERIES.value)
ALLOCATION_NONE = tl.constexpr(Allocation.NONE.value)
ALLOCATION_SEMANTIC = tl.constexpr(Allocation.SEMANTIC.value)
WITHIN_FPS = tl.constexpr(Within.FPS.value)
WITHIN_TOP_SCORE = tl.constexpr(Within.TOP_SCORE.value)
WITHIN_LINSPACE = tl.constexpr(Within.LINSPACE.value)
SEED_CENTER = tl.constexpr(Seed.CENTER.value)
SEED_CORNER = tl.constexpr(Seed.CORNER.value)


@triton.jit
def _finite_or_zero(x):
    return tl.where((x == x) & (tl.abs(x) < float("inf")), x, 0.0)  # noqa: PLR0124  (x == x: not NaN)


@triton.jit
def _order_key(x):
    """Monotone map float32 -> uint32 (float order becomes unsigned integer order), so radix select can count.

    32-bit keys, not 64: the ``[2^bits, N]`` count tiles of the radix passes are the widest live values of
    the finishing program, and they hold half the registers this way.
    """
    bits = (x + 0.0).to(tl.int32, bitcast=True)  # + 0.0 folds -0.0 onto +0.0, as float compares do
    u = bits.to(tl.uint32, bitcast=True)
    all_ones = tl.full((), 0xFFFFFFFF, tl.uint32)
    sign = tl.full((), 0x80000000, tl.uint32)
    return tl.where(bits < 0, u ^ all_ones, u | sign)


@triton.jit
def _kth_largest_key(key, valid, k, RADIX_BITS: tl.constexpr):
    """Largest ``thr`` with ``count(valid & key >= thr) >= k``: the k-th largest valid key (0 <= k <= valid).

    Radix search from the top bit, ``RADIX_BITS`` bits a pass: each pass counts all ``2^RADIX_BITS``
    candidate digits at once in one [digits, N] reduction, so the search costs ``ceil(32 / RADIX_BITS)``
    reductions, not 32. The top pass covers only the bits left over (its wider digits would overflow).

    It stops early once exactly ``k`` keys reach the prefix found so far: the answer is then the smallest of
    them (with distinct float keys, often passes before the last one). The passes are a loop the
    compiler must not unroll: the finishing program runs this code once per view, so an unrolled search (7
    copies of a [32, 256] count tile, ~40% of the kernel's instructions) would be fetched from memory,
    instruction by instruction, on every launch.
    """
    DIGITS: tl.constexpr = 1 << RADIX_BITS
    PASSES: tl.constexpr = (32 + RADIX_BITS - 1) // RADIX_BITS
    TOP_WIDTH: tl.constexpr = 32 - (PASSES - 1) * RADIX_BITS
    digit = tl.arange(0, DIGITS).to(tl.uint32)
    # Invalid entries counted as key 0 instead of masked in every pass: they can only reach a candidate
    # equal to 0, whose count is >= k anyway (k <= valid), so no pass decides differently.
    key0 = tl.where(valid, key, 0)
    prefix = tl.zeros((), dtype=tl.uint32)
    exact = tl.zeros((), dtype=tl.uint32)
    p = tl.zeros((), dtype=tl.int32)
    while (p < PASSES) & (exact == 0):
        shift = ((PASSES - 1 - p) * RADIX_BITS).to(tl.uint32)
        cand = prefix | (digit << shift)  # digit 0 is prefix itself, whose count is >= k by induction
        count = tl.sum((key0[None, :] >= cand[:, None]).to(tl.int32), axis=1)
        hit = (count >= k) & ((p > 0) | (digit < (1 << TOP_WIDTH)))
        # counts fall as the digit grows, so a hit with count == k can only be the largest hit: one max
        # reduction returns the digit (high bits) and whether exactly k keys reach it (low bit)
        code = tl.max(tl.where(hit, digit * 2 + (count == k).to(tl.uint32), 0), axis=0)
        prefix = prefix | ((code >> 1) << shift)
        exact = code & 1
        p += 1
    all_ones = tl.full((), 0xFFFFFFFF, tl.uint32)
    smallest_reaching = tl.min(tl.where(key0 >= prefix, key0, all_ones), axis=0)
    return tl.where(exact != 0, smallest_reaching, prefix)


@triton.jit
def _rank_descending(key, valid, BLOCK: tl.constexpr):
    """Rank of each entry by ``key`` descending among valid entries, ties to the lower index."""
    idx = tl.arange(0, BLOCK)
    ahead = (key[None, :] > key[:, None]) | ((key[None, :] == key[:, None]) & (idx[None, :] < idx[:, None]))
    return tl.sum((ahead & valid[None, :]).to(tl.int32), axis=1)


@triton.jit
def _proportional_split(w, cap, budget, open_, BLOCK_M: tl.constexpr):
    """``allocation.proportional_split`` for one view: floor of shares, then largest fractional parts."""
    # Triton specializes an int argument equal to 1 as a constant, so ``keep - M`` can arrive here as a
    # plain Python 0 (keep = M = 1): make it a tensor before calling tensor methods on it.
    budget = budget + tl.zeros((), dtype=tl.int32)
    wo = tl.where(open_, w, 0.0)
    total = tl.sum(wo, axis=0)
    use_w = (total > 0) & (total < float("inf"))
    x = wo / tl.where(use_w, total, 1.0) * budget.to(tl.float32)
    floor_w = tl.floor(x)
    frac_w = x - floor_w
    capo = tl.where(open_, cap, 0)
    cap_total = tl.maximum(tl.sum(capo, axis=0), 1)
    floor_c = (capo * budget) // cap_total
    frac_c = ((capo * budget) % cap_total).to(tl.float32)
    base = tl.where(use_w, floor_w.to(tl.int32), floor_c)
    frac = tl.where(open_, tl.where(use_w, frac_w, frac_c), -1.0)
    missing = tl.maximum(budget - tl.sum(base, axis=0), 0)
    # closed and padding regions sit at -1, behind every open one, so all entries may be compared
    rank = _rank_descending(frac, frac == frac, BLOCK_M)  # noqa: PLR0124  (an all-true mask of frac's shape)
    return base + ((rank < missing) & open_).to(tl.int32)


@triton.jit
def _linspace_hit(local, cap, count):
    """Is ``local`` one of ``floor(i * cap / count)``, ``i < count``? (see torch_path._linspace_hit)"""
    i = (local * count + cap - 1) // cap
    return (count > 0) & (i < count) & ((i * cap) // tl.maximum(count, 1) == local)


@triton.jit
def geoscaffold_select_kernel(
    attn_ptr, stride_b, stride_h, stride_q, stride_t,
    mask_ptr, stride_mb, stride_mq,
    tables_ptr, qkeep_ptr, nu_ptr, sel_ptr, a_ptr, part_ptr, score_ptr, rank_ptr, budget_ptr, counter_ptr, out_ptr,
    H, Tq, T, V, keep, M, S, QC, head_scale,
    SCORES: tl.constexpr, ALLOCATION: tl.constexpr, WITHIN: tl.constexpr, SEED: tl.constexpr, HAS_MASK: tl.constexpr,
    BLOCK_T: tl.constexpr, BLOCK_H: tl.constexpr, BLOCK_Q: tl.constexpr, BLOCK_TQ: tl.constexpr,
    BLOCK_M: tl.constexpr, BLOCK_SEL: tl.constexpr, CHUNK: tl.constexpr, REGION_CHUNK: tl.constexpr,
    RADIX_BITS_Q: tl.constexpr, RADIX_BITS_T: tl.constexpr, UNROLL_HEADS: tl.constexpr,
):
    pid = tl.program_id(0)
    chunk = tl.program_id(1)
    b = pid // V
    v = pid % V
    SEMANTIC: tl.constexpr = SCORES == SCORES_SEMANTIC
    READS_ATTN: tl.constexpr = SCORES != SCORES_NONE
    # a region split with FPS inside: the pick is a lookup in the center- or corner-seeded order table
    REGION_FPS: tl.constexpr = (ALLOCATION != ALLOCATION_NONE) & (WITHIN == WITHIN_FPS)
    # small grids gather the per-token budgets from registers (a [BLOCK_M, BLOCK_T] match tile of at most
    # 4096 elements: 16 regions of 16x16, no extra registers per the offline report); large ones via scratch
    BUDGET_IN_REGISTERS: tl.constexpr = BLOCK_M * BLOCK_T <= 4096

    t = tl.arange(0, BLOCK_T)
    t_ok = t < T
    attn_view = attn_ptr + b.to(tl.int64) * stride_b + (v * T + t).to(tl.int64) * stride_t

    # ---- phase 1: this program's query chunk --------------------------------------------------------
    if READS_ATTN:
        q_lo = chunk * QC
        q_hi = tl.minimum(q_lo + QC, Tq)
        hh = tl.arange(0, BLOCK_H)
        col_sum = tl.zeros((BLOCK_T,), dtype=tl.float32)
        for q0 in range(q_lo, q_hi, BLOCK_Q):
            q = q0 + tl.arange(0, BLOCK_Q)
            q_ok = q < q_hi
            ld = q_ok[:, None] & t_ok[None, :]
            acc = tl.zeros((BLOCK_Q, BLOCK_T), dtype=tl.float32)
            if UNROLL_HEADS:
                # BLOCK_H independent [BLOCK_Q, BLOCK_T] loads per step, summed in registers: the head sum
                # needs no cross-warp reduction through shared memory
                rows = attn_view[None, :] + (q.to(tl.int64) * stride_q)[:, None]
                for h0 in range(0, H, BLOCK_H):
                    for dh in tl.static_range(BLOCK_H):
                        h = h0 + dh
                        x = tl.load(rows + h.to(tl.int64) * stride_h, mask=ld & (h < H), other=0.0)
                        acc += x.to(tl.float32) * head_scale
            else:
                # [BLOCK_Q, BLOCK_H, BLOCK_T] tiles: every head of the rows is in flight at once. Query axis
                # first on purpose: Triton orders the non-contiguous axes by position, and gives the warps the
                # first one that has room, so they land on queries and the head sum stays inside each thread
                # (heads first put the warps on heads: a shared-memory reduction and barriers every tile).
                ptrs = (attn_view[None, None, :] + (q.to(tl.int64) * stride_q)[:, None, None]
                        + (hh.to(tl.int64) * stride_h)[None, :, None])
                for h0 in range(0, H, BLOCK_H):
                    ld3 = ld[:, None, :] & ((h0 + hh) < H)[None, :, None]
                    tile = tl.load(ptrs + h0 * stride_h, mask=ld3, other=0.0).to(tl.float32)
                    acc += tl.sum(tile * head_scale, axis=1)
            # acc is the head sum times head_scale (exactly, barring subnormals), so this is the head mean
            a = tl.where(ld, _finite_or_zero(acc / (H * head_scale)), 0.0)
            if SEMANTIC:
                mean = tl.sum(a, axis=1) / T
                dev = tl.where(ld, a - mean[:, None], 0.0)
                var = tl.sum(dev * dev, axis=1) / T
                # 64-bit math once for the view's base, 32-bit offsets per element (Tq * T < 2^22)
                view_row0 = pid.to(tl.int64) * Tq
                tl.store(nu_ptr + view_row0 + q, var, mask=q_ok)
                tl.store(a_ptr + view_row0 * T + (q * T)[:, None] + t[None, :], a, mask=ld)
            else:
                if HAS_MASK:
                    q_valid = tl.load(mask_ptr + b * stride_mb + q * stride_mq, mask=q_ok, other=0) != 0
                else:
                    q_valid = q_ok
                col_sum += tl.sum(tl.where(q_valid[:, None], a, 0.0), axis=0)
        if SCORES == SCORES_ALL_QUERIES:
            tl.store(part_ptr + (pid.to(tl.int64) * S + chunk) * T + t, col_sum, mask=t_ok)
        # every thread's workspace stores precede the arrival (acq_rel atomic after a CTA barrier)
        tl.debug_barrier()
        arrived = tl.atomic_add(counter_ptr + pid, 1, sem="acq_rel")
        is_last = arrived == S - 1
    else:
        is_last = chunk == 0

    # ---- phase 2: the last program of the view finishes it ----------------------------------------
    if is_last:
        # the static per-token tables of the final pick, loaded now so that their latency hides behind the
        # selection instead of adding a round trip at its end
        if REGION_FPS:
            if SEED == SEED_CENTER:
                pick_rank = tl.load(tables_ptr + T + t, mask=t_ok, other=0)
            else:
                tl.static_assert(SEED == SEED_CORNER)
                pick_rank = tl.load(tables_ptr + 2 * T + t, mask=t_ok, other=0)
        if READS_ATTN:
            # reset for the next launch: a plain store (nothing in this launch reads the counter again, and
            # the kernel boundary orders it before the next launch's atomics)
            tl.store(counter_ptr + pid, 0)
            tl.debug_barrier()  # the arrival's acquire (one thread) now covers the whole program's loads
            qq = tl.arange(0, BLOCK_TQ)
            # Every load of the finish's first step is issued before its first reduction (a barrier the
            # compiler does not move loads across): the mask, m(n) for every n (a lookup needing n_valid
            # first would be a second round trip) and the variances.
            if HAS_MASK:
                q_valid_all = tl.load(mask_ptr + b * stride_mb + qq * stride_mq, mask=qq < Tq, other=0) != 0
            else:
                q_valid_all = qq < Tq
            if SEMANTIC:
                m_all_valid = tl.load(qkeep_ptr + Tq)
                if HAS_MASK:
                    m_of_n = tl.load(qkeep_ptr + qq, mask=qq < Tq, other=0)
                row0 = pid.to(tl.int64) * Tq
                nu_view = nu_ptr + row0  # scalar base pointers: 32-bit offsets per element below
                sel_view = sel_ptr + row0
                a_view = a_ptr + row0 * T
                nu = tl.load(nu_view + qq, mask=qq < Tq, other=0.0, cache_modifier=".cg")
            n_valid = tl.sum(q_valid_all.to(tl.int32), axis=0)

        if SEMANTIC:
            if HAS_MASK:
                m = tl.where(n_valid == Tq, m_all_valid, tl.sum(tl.where(qq == n_valid, m_of_n, 0), axis=0))
            else:
                m = m_all_valid
            key = _order_key(nu)
            thr = _kth_largest_key(key, q_valid_all, m, RADIX_BITS_Q)
            above = (key > thr) & q_valid_all
            tie = (key == thr) & q_valid_all
            ties_needed = m - tl.sum(above.to(tl.int32), axis=0)
            # One scan gives both running counts (above in the high 16 bits, ties in the low: each <= Tq <
            # 2^16): the ties taken are the first ``ties_needed``, and a chosen query's slot in the compact
            # list counts the chosen ones up to it.
            running = tl.cumsum((above.to(tl.int32) << 16) | tie.to(tl.int32), axis=0)
            running_ties = running & 0xFFFF
            chosen = above | (tie & (running_ties <= ties_needed))
            slot = (running >> 16) + tl.minimum(running_ties, ties_needed) - 1
            # list the chosen queries compactly, then gather their A rows (a [BLOCK_SEL, BLOCK_TQ] match
            # tile finding each slot's query in registers instead was measured offline: +34 registers a
            # thread and +300 instructions, for one L2 round trip a tile)
            tl.store(sel_view + slot, qq, mask=chosen)
            tl.debug_barrier()
            n_chosen = tl.minimum(m, n_valid)  # m(n) <= n for n >= 1; none without valid queries
            total = tl.zeros((BLOCK_T,), dtype=tl.float32)
            for k0 in range(0, n_chosen, BLOCK_SEL):
                k = k0 + tl.arange(0, BLOCK_SEL)
                rows = tl.load(sel_view + k, mask=k < n_chosen, other=0, cache_modifier=".cg")
                ld = (k < n_chosen)[:, None] & t_ok[None, :]
                a = tl.load(a_view + (rows * T)[:, None] + t[None, :], mask=ld, other=0.0, cache_modifier=".cg")
                total += tl.sum(a, axis=0)
            score = tl.where(t_ok, _finite_or_zero(total / m.to(tl.float32)), 0.0)

        if SCORES == SCORES_ALL_QUERIES:
            total = tl.zeros((BLOCK_T,), dtype=tl.float32)
            for c in range(S):
                total += tl.load(part_ptr + (pid.to(tl.int64) * S + c) * T + t, mask=t_ok, other=0.0,
                                 cache_modifier=".cg")
            score = tl.where(t_ok, _finite_or_zero(total / tl.maximum(n_valid, 1).to(tl.float32)), 0.0)

        if ALLOCATION == ALLOCATION_NONE:  # one region, the whole view: it keeps `keep` tokens
            if WITHIN == WITHIN_TOP_SCORE:
                key_t = _order_key(score)
                thr = _kth_largest_key(key_t, t_ok, keep, RADIX_BITS_T)
                above = (key_t > thr) & t_ok
                tie = (key_t == thr) & t_ok
                ties_needed = keep - tl.sum(above.to(tl.int32), axis=0)
                keep_mask = above | (tie & (tl.cumsum(tie.to(tl.int32), axis=0) - 1 < ties_needed))
            elif WITHIN == WITHIN_LINSPACE:
                tl.static_assert(SEED == SEED_CORNER)
                keep_mask = t_ok & _linspace_hit(t, T, keep)
            else:
                tl.static_assert((WITHIN == WITHIN_FPS) & (SEED == SEED_CENTER))  # the global order table
                rank_g = tl.load(tables_ptr + 6 * T + t, mask=t_ok, other=2147483647)
                keep_mask = t_ok & (rank_g < keep)
        else:
            # ---- regions: weights, allocation (SPEC step 3), per-token budget ----
            tl.static_assert((ALLOCATION == ALLOCATION_SEMANTIC) & (SCORES == SCORES_SEMANTIC))
            region = tl.load(tables_ptr + t, mask=t_ok, other=-1)
            r = tl.arange(0, BLOCK_M)
            r_ok = r < M
            cap = tl.load(tables_ptr + 7 * T + r, mask=r_ok, other=0)
            base = pid.to(tl.int64) * T
            # Region sums over [BLOCK_M, REGION_CHUNK] tiles of tokens re-read from scratch: a whole
            # [BLOCK_M, BLOCK_T] membership tile of a large grid would hold ~100 registers a thread for the
            # program's whole life, and cap the occupancy of the attention-streaming phase 1 that shares the
            # kernel. (Summing from registers where the tile is small was tried: it changes the layout of
            # the region vector, and the allocation's [BLOCK_M, BLOCK_M] ranks grew 5x in instructions.)
            tl.store(score_ptr + base + t, score, mask=t_ok)
            tl.debug_barrier()
            w = tl.zeros((BLOCK_M,), dtype=tl.float32)
            for i0 in range(0, T, REGION_CHUNK):
                i = i0 + tl.arange(0, REGION_CHUNK)
                i_ok = i < T
                s_i = tl.load(score_ptr + base + i, mask=i_ok, other=0.0, cache_modifier=".cg")
                member = tl.load(tables_ptr + i, mask=i_ok, other=-1)[None, :] == r[:, None]
                w += tl.sum(tl.where(member, s_i[None, :], 0.0), axis=1)
            w = tl.where((w == w) & (w > 0) & (w < float("inf")), w, 0.0)  # noqa: PLR0124  (not NaN)
            if keep < M:
                n = (r_ok & (_rank_descending(tl.where(r_ok, w, -1.0), r_ok, BLOCK_M) < keep)).to(tl.int32)
            else:
                # the one-token floor, then the spare budget split; every later round re-splits what the
                # clipped regions could not hold among those still open (each round closes every clipped
                # region: M + 1 splits at most, usually 1). One split call site: it is a large inline body.
                n = r_ok.to(tl.int32)
                spare = (keep - M) + tl.zeros((), dtype=tl.int32)
                open_ = r_ok
                rounds = 0
                while (spare > 0) & (rounds <= M):
                    n += _proportional_split(w, cap, spare, open_, BLOCK_M)
                    spare = tl.sum(tl.maximum(n - cap, 0), axis=0)
                    n = tl.minimum(n, cap)
                    open_ = r_ok & (n < cap)
                    rounds += 1
            # per-token budget n[region[t]]: a gather from a register vector, by a [BLOCK_M, BLOCK_T] match
            # where that tile is small, else through scratch memory
            if BUDGET_IN_REGISTERS:
                per_token = tl.sum(tl.where(region[None, :] == r[:, None], n[:, None], 0), axis=0)
            else:
                tl.store(budget_ptr + pid.to(tl.int64) * M + r, n, mask=r_ok)
                tl.debug_barrier()
                per_token = tl.load(budget_ptr + pid.to(tl.int64) * M + region, mask=t_ok, other=0,
                                    cache_modifier=".cg")
            if WITHIN == WITHIN_FPS:  # center- / corner-seeded FPS order
                keep_mask = t_ok & (pick_rank < per_token)
            elif WITHIN == WITHIN_TOP_SCORE:
                # rank of each token inside its region by score (ties: lower token), CHUNK rows at a time;
                # the scores are in score_ptr already (region sums above)
                for i0 in range(0, T, CHUNK):
                    i = i0 + tl.arange(0, CHUNK)
                    i_ok = i < T
                    s_i = tl.load(score_ptr + base + i, mask=i_ok, other=0.0, cache_modifier=".cg")
                    reg_i = tl.load(tables_ptr + i, mask=i_ok, other=-2)
                    ahead = (region[None, :] == reg_i[:, None]) & (
                        (score[None, :] > s_i[:, None]) | ((score[None, :] == s_i[:, None]) & (t[None, :] < i[:, None]))
                    )
                    tl.store(rank_ptr + base + i, tl.sum(ahead.to(tl.int32), axis=1), mask=i_ok)
                tl.debug_barrier()
                rank_s = tl.load(rank_ptr + base + t, mask=t_ok, other=0, cache_modifier=".cg")
                keep_mask = t_ok & (rank_s < per_token)
            else:
                tl.static_assert(WITHIN == WITHIN_LINSPACE)
                local = tl.load(tables_ptr + 3 * T + t, mask=t_ok, other=0)
                cap_t = tl.load(tables_ptr + 4 * T + t, mask=t_ok, other=1)
                if SEED == SEED_CENTER:
                    seed = tl.load(tables_ptr + 5 * T + t, mask=t_ok, other=0)
                    local = (local - seed + cap_t) % cap_t
                keep_mask = t_ok & _linspace_hit(local, cap_t, per_token)

        # ---- sorted compaction: the k-th kept token (ascending) goes to slot k ----
        slot = tl.cumsum(keep_mask.to(tl.int32), axis=0) - 1
        dest = out_ptr + b.to(tl.int64) * V * keep + v * keep + slot
        tl.store(dest, (v * T + t).to(tl.int64), mask=keep_mask & (slot < keep))
