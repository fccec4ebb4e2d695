/*
 * vel_avg: wheel speed from encoder totals, averaged over the last VEL_AVG_SAMPLES ticks.
 *
 * Every 2 kHz tick pushes the count delta since the previous tick into a 25-sample queue and
 * keeps the running sum, so the speed is sum / window with window = 25 * 0.5 ms = 12.5 ms:
 *   mm/s = sum * (2*pi*16 mm / 909.7 counts) / 0.0125 s = sum * 8.8408
 * One count per window is 8.84 mm/s: the resolution of the estimate (about 3 % of 300 mm/s; the
 * wheel loop's integrator averages it out in steady state).
 *
 * configure_wheels gives each wheel its ground distance per count relative to the nominal one
 * (scale, 1/10000): the factor becomes 18106 * scale / 10000 (Q11) and the speed is in ground mm/s.
 * The factor is the wheel's tuning, kept by the caller apart from this run-time state.
 */
#ifndef VEL_AVG_H
#define VEL_AVG_H

#include <stdint.h>

#define VEL_AVG_SAMPLES 25u
/* 8.8408 mm/s per count per window in Q11 (8.8408 * 2048 = 18106): the nominal wheel's factor. Q11
 * keeps a factor up to scale 2 in 16 bits, so the speed is a 16 x 16 bit product */
#define VEL_AVG_MMPS_PER_SUM_Q11 18106u

typedef struct {
    int8_t delta[VEL_AVG_SAMPLES]; /* <= 4 counts per tick at 0.8 m/s; int8 saves 25 bytes */
    uint8_t head;
    uint8_t primed;                /* 0 until the first total is seen (no bogus first delta) */
    int16_t sum;
    int32_t last_total;
} vel_avg_t;

void vel_avg_init(vel_avg_t *v);

/* one tick: the encoder running total at this tick */
void vel_avg_step(vel_avg_t *v, int32_t total);

/* counts in the window (the raw estimate) */
int16_t vel_avg_counts(const vel_avg_t *v);

/* speed in mm/s, rounded (saturated to the int16 range), with the wheel's factor */
int16_t vel_avg_mmps(const vel_avg_t *v, uint16_t mmps_per_sum_q11);

/* the factor of a wheel whose ground distance per count over the nominal is scale_e4 / 10000
 * (5000..20000; 10000 gives VEL_AVG_MMPS_PER_SUM_Q11) */
uint16_t vel_avg_factor_q11(uint16_t scale_e4);

#endif /* VEL_AVG_H */
