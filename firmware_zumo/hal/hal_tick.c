#include "hal_tick.h"

#include <avr/interrupt.h>
#include <util/atomic.h>

#include "hal_encoders.h"
#include "pins.h"

static volatile hal_tick_sample_t sample;

void hal_tick_init(void)
{
    pins_tick_init();
}

ISR(TIMER3_COMPA_vect)
{
    sample.left = hal_enc_left;
    sample.right = hal_enc_right;
    sample.errors = hal_enc_errors;
    sample.count++;
}

void hal_tick_sample(hal_tick_sample_t *s)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        s->count = sample.count;
        s->left = sample.left;
        s->right = sample.right;
        s->errors = sample.errors;
    }
}
