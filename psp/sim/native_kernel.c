/* The cylinder pass of psp.sim.kernel fused into one loop per sample (CPU).
 *
 * Same maths, same float32 operations in the same order as ahead_pass + drill_pass, so the
 * counts and the damage record are bit-identical to the torch path (tests/sim/test_native.py).
 * Compiled with -ffp-contract=off: a fused multiply-add would round differently from torch's
 * separate multiply and add, and move a sample across a voxel face once in a few million.
 *
 * Per drill n and slice j = 0 .. KA + SB - 1 (slice k = j - KA behind the tip; k < 0 ahead),
 * disk pattern (j - shift_n) mod P (KA is a multiple of P), point c = 0 .. C - 1:
 *   s_a = (tip_v[a] - tau_k * fx[a]) + (r u_c * fy[a] + r v_c * fz[a])     voxels,
 *   tau_k = k h + phase_n  (phase and shift place the slices on the axis lattice; 0, 0 = tip)
 *   label = flat[offset + sum_a min(max(s_a, 0), dims_a - 1) * stride_a]
 * counts no-go and bone (and inner bone) for every slice, cancellous for k >= 0, and for
 * k >= 0 marks each preserve voxel whose centre is inside the drill cylinder in the drill's
 * bit record (one bit per preserve ordinal), counting the bits that were 0.
 *
 * One pass reads each sample's coordinates from registers and touches memory three times (the
 * label, and for preserve samples the ordinal and the record byte), where the eager torch
 * path makes about 30 tensor passes (docs/simulator.md, "Performance"). Drills are independent,
 * so a call may split them over threads (pthreads, blocks of drills) with identical results.
 */
#include <math.h>
#include <pthread.h>
#include <stdint.h>

/* label values: passed by psp/sim/native.py from psp.anatomy.labels (-DL_CORTICAL=... etc.) */
#if !defined(L_CORTICAL) || !defined(L_CANCELLOUS) || !defined(L_NOGO) || !defined(L_PRESERVE)
#error "build through psp.sim.native, which defines the label values"
#endif

/* Everything one call needs; drills [lo, hi) of it are independent (own outputs, own record row). */
typedef struct {
    const uint8_t *flat; const int32_t *ordinal; uint8_t *record; int64_t bytes_per;
    const int64_t *rows; const float *tip_v, *fx, *fy, *fz, *to_b, *radius;
    const int64_t *dims, *offset; const float *disks; int64_t P, C; double h; int64_t KA, SB;
    const float *phase; const int64_t *shift;
    double drill_length; int64_t num_preserve, rim; double margin; const uint8_t *inner; int32_t damage;
    int32_t *nogo, *bone, *can; int64_t *new_damage; int32_t *inner_bone;
    int64_t lo, hi;
} job_t;

static void drill_range(const job_t *q) {
    const uint8_t *flat = q->flat; const int32_t *ordinal = q->ordinal; uint8_t *record = q->record;
    const int64_t bytes_per = q->bytes_per, P = q->P, C = q->C, KA = q->KA, SB = q->SB, rim = q->rim;
    const int64_t num_preserve = q->num_preserve;
    const int64_t *rows = q->rows, *dims = q->dims, *offset = q->offset;
    const float *tip_v = q->tip_v, *fx = q->fx, *fy = q->fy, *fz = q->fz, *to_b = q->to_b, *radius = q->radius;
    const float *disks = q->disks; const uint8_t *inner = q->inner; const int32_t damage = q->damage;
    const float *phase = q->phase; const int64_t *shift = q->shift;
    const double h = q->h, drill_length = q->drill_length, margin = q->margin;
    int32_t *nogo = q->nogo, *bone = q->bone, *can = q->can, *inner_bone = q->inner_bone;
    int64_t *new_damage = q->new_damage;
    const float hf = (float)h;
    const int64_t J = KA + SB;
    for (int64_t d = q->lo; d < q->hi; ++d) {
        const float *tv = tip_v + 3 * d, *ex = fx + 3 * d, *ey = fy + 3 * d, *ez = fz + 3 * d;
        const float *tb = to_b + 9 * d; /* row-major [3][3]: tb[3 * b + a] = to_b[b][a] */
        const float r = radius[d], r2 = r * r;
        const int64_t d0 = dims[3 * d], d1 = dims[3 * d + 1], d2 = dims[3 * d + 2];
        const float hi0 = (float)(d0 - 1), hi1 = (float)(d1 - 1), hi2 = (float)(d2 - 1);
        const int64_t st0 = d1 * d2, st1 = d2, off = offset[d];
        const uint8_t *in = inner ? inner + C * d : 0;
        uint8_t *rec = record + rows[d] * bytes_per;
        /* |r (u e_y + v e_z)|_a <= r sqrt(fy_a^2 + fz_a^2) for a point of the disk (u^2 + v^2 <= 1),
         * plus 0.01 voxel for float rounding: the reach of a slice's samples around its axis point */
        float reach[3];
        for (int a = 0; a < 3; ++a) reach[a] = r * sqrtf(ey[a] * ey[a] + ez[a] * ez[a]) + 0.01f;
        int64_t fresh = 0;
        const float ph = phase[d];
        const int64_t sh = ((shift[d] % P) + P) % P;
        for (int64_t j = 0; j < J; ++j) {
            const int64_t k = j - KA;
            const float tau = (float)k * hf + ph;
            const float ax0 = tv[0] - tau * ex[0], ax1 = tv[1] - tau * ex[1], ax2 = tv[2] - tau * ex[2];
            /* every sample of a slice beyond the grid's air padding in some axis (coordinate < 1, or
             * >= the padded size - 1) reads that padding, AIR: all counts are 0, nothing to mark */
            if (ax0 + reach[0] < 1.0f || ax1 + reach[1] < 1.0f || ax2 + reach[2] < 1.0f ||
                ax0 - reach[0] >= hi0 || ax1 - reach[1] >= hi1 || ax2 - reach[2] >= hi2) {
                nogo[J * d + j] = 0;
                bone[J * d + j] = 0;
                if (inner_bone) inner_bone[J * d + j] = 0;
                if (k >= 0) can[SB * d + k] = 0;
                continue;
            }
            const float *pat = disks + 2 * C * ((j - sh + P) % P);
            /* the axial part of the centre test can only fail within margin of either end
             * (slice k lies within h / 2 of k h) */
            const int ends = k >= 0 && ((double)k * h - 0.5 * h < margin ||
                                        (double)k * h + 0.5 * h > drill_length - margin);
            int32_t cn = 0, cb = 0, cc = 0, ci = 0;
            for (int64_t c = 0; c < C; ++c) {
                const float u = r * pat[2 * c], v = r * pat[2 * c + 1];
                const float s0 = ax0 + (u * ey[0] + v * ez[0]);
                const float s1 = ax1 + (u * ey[1] + v * ez[1]);
                const float s2 = ax2 + (u * ey[2] + v * ez[2]);
                const int64_t i0 = (int64_t)(int32_t)fminf(fmaxf(s0, 0.0f), hi0);
                const int64_t i1 = (int64_t)(int32_t)fminf(fmaxf(s1, 0.0f), hi1);
                const int64_t i2 = (int64_t)(int32_t)fminf(fmaxf(s2, 0.0f), hi2);
                const int64_t lin = i0 * st0 + i1 * st1 + i2 + off;
                const uint8_t lab = flat[lin];
                const int is_bone = lab == L_CORTICAL || lab == L_CANCELLOUS;
                cn += lab == L_NOGO;
                cb += is_bone;
                if (in) ci += is_bone && in[c];
                if (k < 0) continue;
                cc += lab == L_CANCELLOUS;
                if (!damage || lab != L_PRESERVE) continue;
                /* the voxel centre in the drill frame B: sample + to_b (centre - sample) */
                const float dl0 = (floorf(s0) - s0) + 0.5f;
                const float dl1 = (floorf(s1) - s1) + 0.5f;
                const float dl2 = (floorf(s2) - s2) + 0.5f;
                if (c >= rim) {
                    float qy = u, qz = v;
                    qy = qy + tb[3] * dl0; qz = qz + tb[6] * dl0;
                    qy = qy + tb[4] * dl1; qz = qz + tb[7] * dl1;
                    qy = qy + tb[5] * dl2; qz = qz + tb[8] * dl2;
                    if (!(qy * qy + qz * qz <= r2)) continue;
                }
                if (ends) {
                    float qx = -tau;
                    qx = qx + tb[0] * dl0;
                    qx = qx + tb[1] * dl1;
                    qx = qx + tb[2] * dl2;
                    if (!(qx <= 0.0f && qx >= -(float)drill_length)) continue;
                }
                const int64_t o = ordinal[lin];
                if (o >= num_preserve) continue;
                const uint8_t bit = (uint8_t)(1u << (o & 7));
                if (!(rec[o >> 3] & bit)) {
                    rec[o >> 3] |= bit;
                    ++fresh;
                }
            }
            nogo[J * d + j] = cn;
            bone[J * d + j] = cb;
            if (inner_bone) inner_bone[J * d + j] = ci;
            if (k >= 0) can[SB * d + k] = cc;
        }
        new_damage[d] = fresh;
    }
}

static void *drill_worker(void *q) {
    drill_range((const job_t *)q);
    return 0;
}

#define MAX_THREADS 64

void psp_cylinder(const uint8_t *flat, const int32_t *ordinal, uint8_t *record, int64_t bytes_per,
                  int64_t n, const int64_t *rows, const float *tip_v, const float *fx, const float *fy,
                  const float *fz, const float *to_b, const float *radius, const int64_t *dims,
                  const int64_t *offset, const float *disks, int64_t P, int64_t C, double h, int64_t KA,
                  int64_t SB, const float *phase, const int64_t *shift, double drill_length, int64_t num_preserve, int64_t rim, double margin,
                  const uint8_t *inner, int32_t damage, int32_t *nogo, int32_t *bone, int32_t *can,
                  int64_t *new_damage, int32_t *inner_bone, int32_t threads) {
    const job_t base = {flat, ordinal, record, bytes_per, rows, tip_v, fx, fy, fz, to_b, radius, dims, offset,
                        disks, P, C, h, KA, SB, phase, shift, drill_length, num_preserve, rim, margin, inner, damage,
                        nogo, bone, can, new_damage, inner_bone, 0, n};
    int64_t t = threads < 1 ? 1 : threads;
    if (t > n) t = n;
    if (t > MAX_THREADS) t = MAX_THREADS;
    if (t <= 1) {
        drill_range(&base);
        return;
    }
    /* contiguous blocks of drills, the last one on the calling thread; a thread that cannot be
     * started leaves its block to the caller, so the result never depends on the threads */
    job_t jobs[MAX_THREADS];
    pthread_t tid[MAX_THREADS];
    int started[MAX_THREADS];
    for (int64_t i = 0; i < t; ++i) {
        jobs[i] = base;
        jobs[i].lo = n * i / t;
        jobs[i].hi = n * (i + 1) / t;
        started[i] = i + 1 < t && pthread_create(&tid[i], 0, drill_worker, &jobs[i]) == 0;
    }
    for (int64_t i = 0; i < t; ++i)
        if (!started[i]) drill_range(&jobs[i]);
    for (int64_t i = 0; i + 1 < t; ++i)
        if (started[i]) pthread_join(tid[i], 0);
}
