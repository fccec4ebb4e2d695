#include <math.h>
#include <stdlib.h>

#include "check.h"
#include "motor_model.h"
#include "vel_avg.h"
#include "wheel_ctrl.h"

typedef struct {
    motor_model_t motor;
    vel_avg_t est;
    uint16_t est_q11; /* the estimate's factor */
    wheel_ctrl_t ctrl;
    wheel_ctrl_params_t params;
    int16_t duty;
    int tick;
} loop_t;

static void loop_init(loop_t *l, double gain, double battery_mv)
{
    motor_model_init(&l->motor, gain, battery_mv);
    vel_avg_init(&l->est);
    l->est_q11 = VEL_AVG_MMPS_PER_SUM_Q11;
    wheel_ctrl_init(&l->ctrl);
    wheel_ctrl_params_init(&l->params, 600, (uint16_t)battery_mv);
    l->duty = 0;
    l->tick = 0;
}

/* one 2 kHz tick of the closed loop, the way zumo_core_tick() runs it */
static void loop_tick(loop_t *l, int16_t target)
{
    vel_avg_step(&l->est, motor_model_step(&l->motor, l->duty));
    l->tick++;
    if (l->tick % WHEEL_CTRL_TICKS == 0) {
        l->duty = wheel_ctrl_step(&l->ctrl, &l->params, target, vel_avg_mmps(&l->est, l->est_q11));
    }
}

typedef struct {
    double peak, min_after_300ms, max_after_300ms, mean_steady;
} step_t;

static step_t run_step(double gain, double battery_mv, int16_t target)
{
    loop_t l;
    loop_init(&l, gain, battery_mv);
    step_t s = {-1e9, 1e9, -1e9, 0};
    int n = 0;
    for (int i = 0; i < 2400; i++) { /* 1.2 s */
        loop_tick(&l, target);
        double v = l.motor.v_mmps;
        s.peak = fmax(s.peak, v);
        if (i >= 600) {
            s.min_after_300ms = fmin(s.min_after_300ms, v);
            s.max_after_300ms = fmax(s.max_after_300ms, v);
        }
        if (i >= 1200) {
            s.mean_steady += v;
            n++;
        }
    }
    s.mean_steady /= n;
    return s;
}

static const struct {
    double gain, mv;
} cases[] = {{1.00, 7400}, {0.97, 7400}, {0.97, 8200}, {0.97, 6600}, {1.00, 8200}};

TEST(test_that_the_wheel_holds_300_mmps_within_2_percent_in_steady_state)
{
    for (unsigned c = 0; c < sizeof cases / sizeof cases[0]; c++) {
        step_t s = run_step(cases[c].gain, cases[c].mv, 300);

        CHECK_NEAR(s.mean_steady, 300.0, 6.0);
    }
}

TEST(test_that_the_step_to_300_is_within_5_percent_after_300_ms_with_under_15_percent_overshoot)
{
    for (unsigned c = 0; c < sizeof cases / sizeof cases[0]; c++) {
        step_t s = run_step(cases[c].gain, cases[c].mv, 300);
        printf("  gain %.2f battery %4.0f mV: overshoot %.2f %%, after 300 ms [%.1f, %.1f] mm/s, mean %.2f\n",
               cases[c].gain, cases[c].mv, (s.peak - 300) / 3.0, s.min_after_300ms, s.max_after_300ms,
               s.mean_steady);

        CHECK(s.peak < 300 * 1.15);
        CHECK(s.min_after_300ms > 300 * 0.95);
        CHECK(s.max_after_300ms < 300 * 1.05);
    }
}

TEST(test_that_a_reverse_step_settles_like_a_forward_one)
{
    loop_t l;
    loop_init(&l, 0.97, 7400);

    for (int i = 0; i < 2000; i++) {
        loop_tick(&l, -300);
    }

    CHECK_NEAR(l.motor.v_mmps, -300.0, 6.0);
    CHECK(l.duty < 0);
}

TEST(test_that_a_long_saturated_period_does_not_wind_up)
{
    /* 800 mm/s is beyond the 0.97-gain wheel's 698 mm/s: the output sits at 400 for 3 s */
    loop_t l;
    loop_init(&l, 0.97, 7400);
    for (int i = 0; i < 6000; i++) {
        loop_tick(&l, 800);
    }
    int16_t saturated_duty = l.duty;
    int32_t integ_at_saturation = l.ctrl.integ_q10;

    double low = 1e9;
    double peak_after_300ms = -1e9;
    for (int i = 0; i < 2000; i++) {
        loop_tick(&l, 300);
        low = fmin(low, l.motor.v_mmps);
        if (i >= 600) {
            peak_after_300ms = fmax(peak_after_300ms, fabs(l.motor.v_mmps - 300));
        }
    }

    CHECK_EQ(saturated_duty, 400);
    CHECK(labs((long)integ_at_saturation) <= 20L * 1024); /* bounded: <= 20 duty stored */
    CHECK(low > 300 * 0.85);               /* undershoot on the way down bounded */
    CHECK(peak_after_300ms < 300 * 0.05);  /* and back within 5 % like a fresh step */
}

TEST(test_that_the_integrator_stays_within_its_clamp_when_the_wheel_is_blocked)
{
    wheel_ctrl_t c;
    wheel_ctrl_params_t p;
    wheel_ctrl_init(&c);
    wheel_ctrl_params_init(&p, 600, 7400);

    for (int i = 0; i < 10000; i++) {
        wheel_ctrl_step(&c, &p, 50, 0); /* target reachable by duty, wheel does not move */
    }

    CHECK(c.integ_q10 <= WHEEL_CTRL_I_MAX_Q10);
    CHECK(c.integ_q10 > 0);
    CHECK(c.duty <= 400);
}

TEST(test_that_a_zero_target_gives_zero_duty_and_clears_the_loop)
{
    wheel_ctrl_t c;
    wheel_ctrl_params_t p;
    wheel_ctrl_init(&c);
    wheel_ctrl_params_init(&p, 600, 7400);
    for (int i = 0; i < 100; i++) {
        wheel_ctrl_step(&c, &p, 300, 100);
    }

    int16_t d = wheel_ctrl_step(&c, &p, 0, 250);

    CHECK_EQ(d, 0);
    CHECK_EQ(c.integ_q10, 0);
    CHECK_EQ(c.ref_q8, 0);
}

TEST(test_that_the_feed_forward_scales_with_the_battery_voltage)
{
    wheel_ctrl_params_t nominal, full, unknown;
    wheel_ctrl_params_init(&nominal, 600, 7400);
    wheel_ctrl_params_init(&full, 600, 8200);
    wheel_ctrl_params_init(&unknown, 600, 0);

    CHECK_NEAR(nominal.ff_q16 / 65536.0, 400.0 / 720.0, 1e-4);
    CHECK_NEAR(full.ff_q16 / 65536.0, 400.0 / 720.0 * 7400.0 / 8200.0, 1e-4);
    CHECK_EQ(unknown.ff_q16, nominal.ff_q16);
}

TEST(test_that_duty_saturates_at_plus_minus_400)
{
    wheel_ctrl_t c;
    wheel_ctrl_params_t p;
    wheel_ctrl_init(&c);
    wheel_ctrl_params_init(&p, 5000, 7400);

    int16_t up = 0, down = 0;
    for (int i = 0; i < 50; i++) {
        up = wheel_ctrl_step(&c, &p, 800, -500);
    }
    wheel_ctrl_init(&c);
    for (int i = 0; i < 50; i++) {
        down = wheel_ctrl_step(&c, &p, -800, 500);
    }

    CHECK_EQ(up, 400);
    CHECK_EQ(down, -400);
}

static uint32_t ff17(const wheel_ctrl_params_t *p)
{
    return p->ff_q16 + ((uint32_t)p->ff_q16_hi << 16);
}

static int32_t ff_of(const wheel_ctrl_params_t *p, int16_t target)
{
    return ((int32_t)target * (int32_t)ff17(p) + 32768) >> 16;
}

TEST(test_that_a_new_target_between_periods_takes_its_feed_forward_at_once_and_keeps_the_pi_part)
{
    wheel_ctrl_t c;
    wheel_ctrl_params_t p;
    wheel_ctrl_init(&c);
    wheel_ctrl_params_init(&p, 600, 7400);
    for (int i = 0; i < 20; i++) {
        wheel_ctrl_step(&c, &p, 300, 100); /* the wheel lags the reference: P and I push */
    }
    int32_t ref = c.ref_q8, integ = c.integ_q10;
    int16_t pi = c.pi;

    int16_t d = wheel_ctrl_retarget(&c, &p, 200);
    int16_t saturated = wheel_ctrl_retarget(&c, &p, 800);

    CHECK(pi > 0);
    CHECK_EQ(d, ff_of(&p, 200) + pi);
    CHECK_EQ(saturated, 400);
    CHECK_EQ(c.ref_q8, ref);      /* the reference and the integrator move only at the period */
    CHECK_EQ(c.integ_q10, integ);
    CHECK_EQ(c.pi, pi);
}

TEST(test_that_a_zero_target_between_periods_stops_at_once_and_clears_the_loop)
{
    wheel_ctrl_t c;
    wheel_ctrl_params_t p;
    wheel_ctrl_init(&c);
    wheel_ctrl_params_init(&p, 600, 7400);
    for (int i = 0; i < 20; i++) {
        wheel_ctrl_step(&c, &p, 300, 250);
    }

    int16_t d = wheel_ctrl_retarget(&c, &p, 0);
    int16_t from_rest = wheel_ctrl_retarget(&c, &p, -300);

    CHECK_EQ(d, 0);
    CHECK_EQ(c.ref_q8, 0);
    CHECK_EQ(c.integ_q10, 0);
    CHECK_EQ(from_rest, ff_of(&p, -300)); /* from rest the feed-forward alone */
}

/* ------------------------------------------------------------------ configure_wheels */

TEST(test_that_the_nominal_wheel_scale_leaves_kp_and_ff_bit_identical)
{
    const uint16_t mvs[] = {0, 5500, 6600, 7400, 8200, 9000};
    for (uint16_t kp = 0; kp <= 5000; kp += 25) {
        for (unsigned b = 0; b < sizeof mvs / sizeof mvs[0]; b++) {
            wheel_ctrl_params_t p;
            wheel_ctrl_params_init(&p, kp, mvs[b]);
            int16_t kp0 = p.kp_q10;
            uint32_t ff0 = ff17(&p);
            wheel_ctrl_params_set_scale(&p, 10000);

            CHECK_EQ(p.inv_scale_q14, WHEEL_CTRL_INV_SCALE_ONE);
            CHECK_EQ(p.kp_q10, kp0);
            CHECK_EQ(ff17(&p), ff0);
            CHECK_EQ(p.ff_q16_hi, 0);
            CHECK_EQ(kp0, (int16_t)(((uint32_t)kp * 1024u + 500u) / 1000u)); /* the formula before 0x07 */
            CHECK_EQ(ff0, (uint16_t)(WHEEL_CTRL_FF_NUM / (mvs[b] < 5500 || mvs[b] > 9000 ? 7400u : mvs[b])));
        }
    }
}

TEST(test_that_a_wheel_scale_divides_kp_and_ff_and_survives_kp_and_battery_updates)
{
    wheel_ctrl_params_t p;
    wheel_ctrl_params_init(&p, 600, 7400);
    uint32_t ff_nominal = ff17(&p);
    wheel_ctrl_params_set_scale(&p, 12500);

    CHECK_NEAR(ff17(&p), ff_nominal / 1.25, 1.0);
    CHECK_NEAR(p.kp_q10, 614 / 1.25, 1.0);
    wheel_ctrl_params_set_kp(&p, 5000);
    CHECK_NEAR(p.kp_q10, 5120 / 1.25, 1.0);
    wheel_ctrl_params_set_battery(&p, 5500);
    CHECK_NEAR(ff17(&p), (WHEEL_CTRL_FF_NUM / 5500) / 1.25, 1.0);
    wheel_ctrl_params_set_scale(&p, 5000); /* the smallest wheel: twice the duty per ground mm/s */
    CHECK_NEAR(ff17(&p), 2.0 * (WHEEL_CTRL_FF_NUM / 5500), 2.0);
    CHECK_EQ(p.ff_q16_hi, 1);
    CHECK_EQ(p.kp_q10, 10240);
    wheel_ctrl_t c;
    wheel_ctrl_init(&c);
    CHECK_EQ(wheel_ctrl_retarget(&c, &p, 200), ff_of(&p, 200)); /* the 17th bit counts */
    CHECK(ff_of(&p, 200) > 290); /* 200 * 97972 / 65536 = 299: without the bit it would be 99 */
}

/* the closed loop of one wheel whose ground distance per count is `scale` times the nominal one:
 * the motor model turns the wheel (its surface speed at the nominal 16 mm radius, which the encoder
 * counts), the ground moves `scale` times as far; estimator and loop configured with that scale */
static step_t run_ground_step(double gain, double scale, int16_t ground_target)
{
    loop_t l;
    loop_init(&l, gain, 7400);
    uint16_t s_e4 = (uint16_t)lround(scale * 10000);
    l.est_q11 = vel_avg_factor_q11(s_e4);
    wheel_ctrl_params_set_scale(&l.params, s_e4);
    step_t s = {-1e9, 1e9, -1e9, 0};
    int n = 0;
    for (int i = 0; i < 2400; i++) {
        loop_tick(&l, ground_target);
        double v = l.motor.v_mmps * scale; /* ground */
        s.peak = fmax(s.peak, v);
        if (i >= 600) {
            s.min_after_300ms = fmin(s.min_after_300ms, v);
            s.max_after_300ms = fmax(s.max_after_300ms, v);
        }
        if (i >= 1200) {
            s.mean_steady += v;
            n++;
        }
    }
    s.mean_steady /= n;
    return s;
}

TEST(test_that_a_scaled_wheel_holds_its_ground_target_like_a_nominal_one)
{
    const double scales[] = {0.9, 0.95, 1.08, 1.1};
    for (unsigned k = 0; k < sizeof scales / sizeof scales[0]; k++) {
        for (unsigned c = 0; c < 2; c++) {
            double gain = c ? 0.97 : 1.0;
            step_t s = run_ground_step(gain, scales[k], 300);
            printf("  scale %.2f gain %.2f: overshoot %.2f %%, after 300 ms [%.1f, %.1f], mean %.2f ground mm/s\n",
                   scales[k], gain, (s.peak - 300) / 3.0, s.min_after_300ms, s.max_after_300ms, s.mean_steady);

            CHECK_NEAR(s.mean_steady, 300.0, 6.0);
            CHECK(s.peak < 300 * 1.15);
            CHECK(s.min_after_300ms > 300 * 0.95);
            CHECK(s.max_after_300ms < 300 * 1.05);
        }
    }
}

TEST(test_that_without_the_scale_a_bigger_wheel_misses_its_ground_target)
{
    /* the control for the test above: the same 10 % bigger wheel, the loop left nominal */
    loop_t l;
    loop_init(&l, 1.0, 7400);
    double mean = 0;
    for (int i = 0; i < 2400; i++) {
        loop_tick(&l, 300);
        if (i >= 1200) {
            mean += l.motor.v_mmps * 1.1 / 1200;
        }
    }

    CHECK(mean > 300 * 1.08);
}
