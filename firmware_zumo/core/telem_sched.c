#include "telem_sched.h"

#include "zumo_hw.h"

void telem_sched_init(telem_sched_t *t)
{
    t->acc = 0;
}

uint8_t telem_sched_step(telem_sched_t *t, uint8_t hz)
{
    t->acc = (uint16_t)(t->acc + hz);
    if (t->acc < ZUMO_TICK_HZ) {
        return 0;
    }
    t->acc = (uint16_t)(t->acc - ZUMO_TICK_HZ);
    return 1;
}
