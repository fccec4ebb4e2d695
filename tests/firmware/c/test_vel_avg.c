#include <math.h>

#include "check.h"
#include "vel_avg.h"

/* an ideal encoder moving at `counts_per_tick` */
static int32_t total_at(double counts_per_tick, int tick)
{
    return (int32_t)floor(counts_per_tick * tick);
}

TEST(test_that_constant_speed_is_estimated_within_one_count_per_window)
{
    const double rates[] = {0.37, 1.0, 1.37, 2.26, -1.81, 3.9};
    for (unsigned r = 0; r < sizeof rates / sizeof rates[0]; r++) {
        vel_avg_t v;
        vel_avg_init(&v);
        int tick = 0;
        for (; tick <= 30; tick++) {
            vel_avg_step(&v, total_at(rates[r], tick));
        }
        for (int k = 0; k < 500; k++, tick++) {
            vel_avg_step(&v, total_at(rates[r], tick));

            CHECK_NEAR(vel_avg_counts(&v), rates[r] * VEL_AVG_SAMPLES, 1.0);
        }
    }
}

TEST(test_that_the_estimate_converts_counts_per_window_to_mmps)
{
    vel_avg_t v;
    vel_avg_init(&v);
    /* 300 mm/s = 300 / 0.110508 mm per count / 2000 ticks/s = 1.3573 counts per tick */
    const double rate = 300.0 / (2.0 * M_PI * 16.0 / 909.7) / 2000.0;
    double sum = 0;
    int n = 0;

    for (int tick = 0; tick < 4000; tick++) {
        vel_avg_step(&v, total_at(rate, tick));
        if (tick > 100) {
            sum += vel_avg_mmps(&v, VEL_AVG_MMPS_PER_SUM_Q11);
            n++;
        }
    }

    CHECK_NEAR(sum / n, 300.0, 1.0);
}

TEST(test_that_a_step_change_settles_in_25_samples)
{
    vel_avg_t v;
    vel_avg_init(&v);
    int32_t total = 0;
    for (int i = 0; i < 50; i++) {
        total = i; /* 1 count per tick */
        vel_avg_step(&v, total);
    }
    int16_t before = vel_avg_counts(&v);

    for (int i = 0; i < 24; i++) {
        total += 3; /* now 3 counts per tick */
        vel_avg_step(&v, total);
    }
    int16_t after_24 = vel_avg_counts(&v);
    total += 3;
    vel_avg_step(&v, total);
    int16_t after_25 = vel_avg_counts(&v);

    CHECK_EQ(before, 25);
    CHECK(after_24 != 75);
    CHECK_EQ(after_25, 75);
}

TEST(test_that_the_first_sample_does_not_count_the_boot_offset_as_motion)
{
    vel_avg_t v;
    vel_avg_init(&v);

    vel_avg_step(&v, 123456);
    vel_avg_step(&v, 123456);

    CHECK_EQ(vel_avg_counts(&v), 0);
}

TEST(test_that_the_estimate_survives_the_int32_wrap_of_the_totals)
{
    vel_avg_t v;
    vel_avg_init(&v);
    uint32_t total = 0x7FFFFFF0u;

    for (int i = 0; i < 40; i++) {
        vel_avg_step(&v, (int32_t)total);
        total += 2;
    }

    CHECK_EQ(vel_avg_counts(&v), 50);
}

/* configure_wheels: the wheel's ground distance per count relative to the nominal one */
TEST(test_that_the_nominal_wheel_scale_leaves_every_estimate_bit_identical)
{
    vel_avg_t v;
    vel_avg_init(&v);
    uint16_t q11 = vel_avg_factor_q11(10000);

    CHECK_EQ(q11, VEL_AVG_MMPS_PER_SUM_Q11);
    for (int32_t sum = -25 * 127; sum <= 25 * 127; sum++) {
        v.sum = (int16_t)sum;
        /* the estimate in Q12 (8.8408 * 4096 = 36212), as it was computed before wheel scales */
        CHECK_EQ(vel_avg_mmps(&v, q11), (int16_t)(((int32_t)sum * 36212 + 2048) >> 12));
    }
}

TEST(test_that_a_wheel_scale_turns_the_estimate_into_ground_speed)
{
    const uint16_t scales[] = {5000, 9137, 10800, 20000};
    for (unsigned k = 0; k < sizeof scales / sizeof scales[0]; k++) {
        vel_avg_t v;
        vel_avg_init(&v);
        uint16_t q11 = vel_avg_factor_q11(scales[k]);
        for (int32_t sum = -200; sum <= 200; sum++) {
            v.sum = (int16_t)sum;
            double want = sum * (2.0 * M_PI * 16.0 / 909.7) / 0.0125 * scales[k] / 10000.0;

            CHECK_NEAR(vel_avg_mmps(&v, q11), want, 0.5 + fabs(want) * 1e-4);
        }
    }
}

TEST(test_that_an_absurd_sum_at_the_largest_scale_saturates_instead_of_wrapping)
{
    vel_avg_t v;
    vel_avg_init(&v);
    uint16_t q11 = vel_avg_factor_q11(20000);

    v.sum = 25 * 127;
    CHECK_EQ(vel_avg_mmps(&v, q11), 32767);
    v.sum = -25 * 127;
    CHECK_EQ(vel_avg_mmps(&v, q11), -32768);
}
