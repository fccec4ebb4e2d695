#include "wheel_ctrl.h"

/* the wheel's own kp and ff from the nominal ones (inv 16384: unchanged, exactly) */
static void rescale(wheel_ctrl_params_t *p)
{
    /* kp_base <= 5120, inv <= 32768: < 2^28; ff_base < 2^16: < 2^31 */
    p->kp_q10 = (int16_t)(((uint32_t)(uint16_t)p->kp_base_q10 * p->inv_scale_q14 + 8192u) >> 14);
    uint32_t ff = ((uint32_t)p->ff_base_q16 * p->inv_scale_q14 + 8192u) >> 14;
    p->ff_q16 = (uint16_t)ff;
    p->ff_q16_hi = (uint8_t)(ff >> 16);
}

void wheel_ctrl_params_set_kp(wheel_ctrl_params_t *p, uint16_t kp_milli)
{
    /* kp_milli <= 5000 (spec max) -> kp_q10 <= 5120 (10240 for the smallest wheel) */
    p->kp_base_q10 = (int16_t)(((uint32_t)kp_milli * 1024u + 500u) / 1000u);
    rescale(p);
}

uint16_t wheel_ctrl_ff_base(uint16_t battery_mv)
{
    if (battery_mv < 5500u || battery_mv > 9000u) {
        battery_mv = WHEEL_CTRL_NOMINAL_MV;
    }
    return (uint16_t)(WHEEL_CTRL_FF_NUM / battery_mv);
}

void wheel_ctrl_params_set_ff_base(wheel_ctrl_params_t *p, uint16_t ff_base_q16)
{
    p->ff_base_q16 = ff_base_q16;
    rescale(p);
}

void wheel_ctrl_params_set_battery(wheel_ctrl_params_t *p, uint16_t battery_mv)
{
    wheel_ctrl_params_set_ff_base(p, wheel_ctrl_ff_base(battery_mv));
}

void wheel_ctrl_params_set_scale(wheel_ctrl_params_t *p, uint16_t scale_e4)
{
    /* 16384 * 10000 / scale, rounded; 10000 -> 16384 exactly (the spec's range keeps it <= 32768) */
    p->inv_scale_q14 = (uint16_t)((163840000UL + scale_e4 / 2u) / scale_e4);
    rescale(p);
}

void wheel_ctrl_params_init(wheel_ctrl_params_t *p, uint16_t kp_milli, uint16_t battery_mv)
{
    p->inv_scale_q14 = WHEEL_CTRL_INV_SCALE_ONE;
    p->ff_base_q16 = 0;
    wheel_ctrl_params_set_kp(p, kp_milli);
    wheel_ctrl_params_set_battery(p, battery_mv);
}

void wheel_ctrl_init(wheel_ctrl_t *c)
{
    c->ref_q8 = 0;
    c->integ_q10 = 0;
    c->pi = 0;
    c->duty = 0;
}

static int32_t clamp32(int32_t x, int32_t lo, int32_t hi)
{
    return x < lo ? lo : (x > hi ? hi : x);
}

static int32_t ff_duty(const wheel_ctrl_params_t *p, int16_t target_mmps)
{
    /* target * ff, ff < 2^17 (|target| <= 1600: < 2^28): a 16 x 16 -> 32 bit product (it is on the
     * command's path to the PWM) plus target << 16 for ff's 17th bit (a small wheel only) */
    int32_t x = (int32_t)target_mmps * p->ff_q16;
    if (p->ff_q16_hi) {
        x += (int32_t)((uint32_t)(int32_t)target_mmps << 16);
    }
    return (x + 32768) >> 16;
}

static int16_t set_duty(wheel_ctrl_t *c, int32_t u)
{
    c->duty = (int16_t)clamp32(u, -ZUMO_DUTY_MAX, ZUMO_DUTY_MAX);
    return c->duty;
}

int16_t wheel_ctrl_step(wheel_ctrl_t *c, const wheel_ctrl_params_t *p, int16_t target_mmps, int16_t measured_mmps)
{
    if (target_mmps == 0) {
        wheel_ctrl_init(c);
        return 0;
    }
    /* |target| <= 1600: (target*256 - ref) * 13 < 2^24; >> on signed is arithmetic on gcc */
    c->ref_q8 += (((int32_t)target_mmps * 256 - c->ref_q8) * WHEEL_CTRL_REF_GAIN_Q8) >> 8;
    int32_t ref = (c->ref_q8 + 128) >> 8;
    int32_t e = ref - measured_mmps;                     /* |e| < 2^12 */
    int32_t p_q10 = (int32_t)p->kp_q10 * e;              /* < 5120 * 2^12 < 2^25 */
    int32_t i_new = clamp32(c->integ_q10 + (p_q10 >> WHEEL_CTRL_TI_SHIFT), -WHEEL_CTRL_I_MAX_Q10,
                            WHEEL_CTRL_I_MAX_Q10);
    int32_t ff = ff_duty(p, target_mmps);
    int32_t pi = (p_q10 + i_new) >> 10;                  /* < 2^15: 2^25 >> 10 + 200 */
    /* conditional integration: when the output saturates in the direction the error pushes,
     * keep the old integrator, so a long saturated period leaves nothing to unwind */
    if ((ff + pi > ZUMO_DUTY_MAX && e > 0) || (ff + pi < -ZUMO_DUTY_MAX && e < 0)) {
        pi = (p_q10 + c->integ_q10) >> 10;
    } else {
        c->integ_q10 = i_new;
    }
    c->pi = (int16_t)pi;
    return set_duty(c, ff + pi);
}

int16_t wheel_ctrl_retarget(wheel_ctrl_t *c, const wheel_ctrl_params_t *p, int16_t target_mmps)
{
    if (target_mmps == 0) {
        wheel_ctrl_init(c);
        return 0;
    }
    return set_duty(c, ff_duty(p, target_mmps) + c->pi);
}
