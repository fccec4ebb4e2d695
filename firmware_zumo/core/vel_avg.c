#include "vel_avg.h"

void vel_avg_init(vel_avg_t *v)
{
    for (uint8_t i = 0; i < VEL_AVG_SAMPLES; i++) {
        v->delta[i] = 0;
    }
    v->head = 0;
    v->primed = 0;
    v->sum = 0;
    v->last_total = 0;
}

uint16_t vel_avg_factor_q11(uint16_t scale_e4)
{
    /* 18106 * 20000 < 2^29; 10000 -> 18106 exactly, 20000 -> 36212 */
    return (uint16_t)(((uint32_t)VEL_AVG_MMPS_PER_SUM_Q11 * scale_e4 + 5000u) / 10000u);
}

void vel_avg_step(vel_avg_t *v, int32_t total)
{
    int32_t d = 0;
    if (v->primed) {
        /* unsigned subtraction: the totals may wrap (signed overflow is undefined) */
        d = (int32_t)((uint32_t)total - (uint32_t)v->last_total);
    }
    v->primed = 1;
    v->last_total = total;
    if (d > 127) {
        d = 127;  /* impossible for a real wheel (~4 counts/tick max); keeps the queue in int8 */
    } else if (d < -127) {
        d = -127;
    }
    v->sum = (int16_t)(v->sum - v->delta[v->head] + d);
    v->delta[v->head] = (int8_t)d;
    v->head = (uint8_t)(v->head + 1u == VEL_AVG_SAMPLES ? 0u : v->head + 1u);
}

int16_t vel_avg_counts(const vel_avg_t *v)
{
    return v->sum;
}

int16_t vel_avg_mmps(const vel_avg_t *v, uint16_t mmps_per_sum_q11)
{
    /* |sum| <= 25 * 127, times at most 36212 (Q11) fits in int32; >> is arithmetic for signed on gcc.
     * Nominal: sum * 18106 + 1024 >> 11 == sum * 36212 + 2048 >> 12 (the Q12 form, bit for bit) */
    int32_t mmps = ((int32_t)v->sum * (int32_t)mmps_per_sum_q11 + 1024) >> 11;
    return (int16_t)(mmps > 32767 ? 32767 : (mmps < -32768 ? -32768 : mmps));
}
