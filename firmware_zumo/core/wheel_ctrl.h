/*
 * wheel_ctrl: one wheel's speed loop, run at WHEEL_CTRL_HZ (every 4th 2 kHz tick).
 *
 * Control law (two degrees of freedom: feed-forward + PI against a reference model):
 *   r[k+1] = r[k] + (target - r[k]) * 13/256         first-order reference, tau = 2 ms*256/13
 *                                                    = 39 ms (plant 35 ms + half the 12.5 ms
 *                                                    averaging window)
 *   e      = r - measured                            [mm/s]
 *   I     += kp * e * dt / Ti                        Ti = 16 * 2 ms = 32 ms, |I| <= 200 duty,
 *                                                    not updated when that would push a
 *                                                    saturated output further (no wind-up)
 *   duty   = clamp(ff * target + kp * e + I, -400, 400)
 *   ff     = 400 / 720 mm/s * 7400 mV / battery_mv   (duty 400 = 0.72 m/s at 7.4 V)
 * The feed-forward alone gives the plant's own first-order step (95 % after ~105 ms); since the
 * reference model predicts that response, e stays near 0 for a nominal wheel and the PI term
 * only corrects the mismatch (per-wheel gain, battery, stiction), so the step does not
 * overshoot. With the integrator the steady-state error to a constant target is zero up to
 * the 8.8 mm/s quantisation of the estimate, which the loop dithers around (mean error < 1 %).
 * target == 0 means stop: duty 0 (coast), integrator and reference reset.
 *
 * A new target between two periods (wheel_ctrl_retarget) takes effect at once: the duty becomes
 * ff * new target + the P + I output of the last period. The PI part, the reference and the
 * integrator move only at the period, so the loop keeps its 2 ms rhythm and its tuning; the
 * feed-forward, which does the work of a step, does not wait for it.
 */
#ifndef WHEEL_CTRL_H
#define WHEEL_CTRL_H

#include <stdint.h>

#include "zumo_hw.h" /* ZUMO_TICK_HZ, ZUMO_DUTY_MAX */

#define WHEEL_CTRL_HZ 500u
#define WHEEL_CTRL_TICKS (ZUMO_TICK_HZ / WHEEL_CTRL_HZ)
#define WHEEL_CTRL_REF_GAIN_Q8 13        /* dt / tau_ref = 2 ms / 39 ms = 13 / 256 */
#define WHEEL_CTRL_TI_SHIFT 4            /* dt / Ti = 2 ms / 32 ms = 1 / 2^4 */
#define WHEEL_CTRL_I_MAX_Q10 (200L * 1024L)
#define WHEEL_CTRL_NOMINAL_MV 7400u
#define WHEEL_CTRL_FULL_DUTY_MMPS 720u   /* free speed at full duty and the nominal battery */
/* feed-forward duty per mm/s in Q16 at battery_mv: FF_NUM / battery_mv, with
 * FF_NUM = (400 / 720) * 7400 * 65536, rounded = 269425778 (a 32-bit constant: one 32 / 16 division) */
#define WHEEL_CTRL_FF_NUM                                                                                  \
    ((uint32_t)(((uint64_t)ZUMO_DUTY_MAX * WHEEL_CTRL_NOMINAL_MV * 65536u + WHEEL_CTRL_FULL_DUTY_MMPS / 2u) / \
                WHEEL_CTRL_FULL_DUTY_MMPS))

/* configure_wheels: speeds in ground mm/s. A wheel whose ground distance per count is `scale`
 * times the nominal one (1 / inv) needs 1/scale of the duty per ground mm/s, and its error in ground
 * mm/s is scale times the nominal one: kp and ff are divided by scale, so the loop in ground units is
 * exactly the nominal loop (same dynamics, same tuning). Nominal: inv_scale_q14 = 16384, and kp_q10,
 * ff_q16 are the nominal ones bit for bit (ff_q16_hi 0). */
#define WHEEL_CTRL_INV_SCALE_ONE 16384u

typedef struct {
    int16_t kp_q10;         /* kp in duty per (ground) mm/s, Q10 (kp_milli * 1024 / 1000 / scale) */
    uint16_t ff_q16;        /* feed-forward duty per (ground) mm/s, Q16: the low 16 bits, */
    uint8_t ff_q16_hi;      /* and bit 16 (up to 2 * 48986 at 5.5 V for the smallest wheel) */
    int16_t kp_base_q10;    /* the nominal wheel's */
    uint16_t ff_base_q16;
    uint16_t inv_scale_q14; /* 16384 / scale (scale 0.5..2: 8192..32768) */
} wheel_ctrl_params_t;

typedef struct {
    int32_t ref_q8;   /* reference-model speed, mm/s Q8 */
    int32_t integ_q10;/* integrator, duty Q10 */
    int16_t pi;       /* kp * e + I of the last period, duty (kept by a new target until the next) */
    int16_t duty;
} wheel_ctrl_t;

void wheel_ctrl_params_init(wheel_ctrl_params_t *p, uint16_t kp_milli, uint16_t battery_mv);
void wheel_ctrl_params_set_kp(wheel_ctrl_params_t *p, uint16_t kp_milli);
/* battery outside 5500..9000 mV (not measured, USB power) uses the nominal 7400 mV */
void wheel_ctrl_params_set_battery(wheel_ctrl_params_t *p, uint16_t battery_mv);
/* the nominal feed-forward for a battery voltage (one division), and setting it: two wheels share one */
uint16_t wheel_ctrl_ff_base(uint16_t battery_mv);
void wheel_ctrl_params_set_ff_base(wheel_ctrl_params_t *p, uint16_t ff_base_q16);
/* the wheel's ground distance per count over the nominal, in 1/10000 (5000..20000; 10000 nominal) */
void wheel_ctrl_params_set_scale(wheel_ctrl_params_t *p, uint16_t scale_e4);

void wheel_ctrl_init(wheel_ctrl_t *c);

/* one control period: returns the new duty (-400..400) */
int16_t wheel_ctrl_step(wheel_ctrl_t *c, const wheel_ctrl_params_t *p, int16_t target_mmps, int16_t measured_mmps);

/* the output for a target that just changed, now (between periods): returns the new duty */
int16_t wheel_ctrl_retarget(wheel_ctrl_t *c, const wheel_ctrl_params_t *p, int16_t target_mmps);

#endif /* WHEEL_CTRL_H */
