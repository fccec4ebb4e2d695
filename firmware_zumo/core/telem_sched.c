#include "telem_sched.h"

#include "zumo_core.h"

void telem_sched_init(telem_sched_t *t, uint8_t hz)
{
    t->acc = 0;
    t->hz = hz;
}

void telem_sched_set_hz(telem_sched_t *t, uint8_t hz)
{
    if (hz != t->hz) {
        telem_sched_init(t, hz);
    }
}

uint8_t telem_sched_step(telem_sched_t *t)
{
    t->acc = (uint16_t)(t->acc + t->hz);
    if (t->acc < ZUMO_TICK_HZ) {
        return 0;
    }
    t->acc = (uint16_t)(t->acc - ZUMO_TICK_HZ);
    return 1;
}
