#include "hal_adc.h"

#include "pins.h"

static uint16_t acc;      /* 16 x raw (exponential average, raw <= 1023 so <= 16368) */
static uint8_t primed;

void hal_adc_init(void)
{
    acc = 0;
    primed = 0;
    pins_adc_init();  /* starts the first conversion */
}

void hal_adc_poll(void)
{
    if (ADCSRA & (1 << ADSC)) {
        return;  /* conversion still running */
    }
    uint16_t raw = ADC;
    ADCSRA |= (1 << ADSC);
    if (!primed) {
        acc = (uint16_t)(raw << 4);
        primed = 1;
    } else {
        acc = (uint16_t)(acc - (acc >> 4) + raw);
    }
}

uint16_t hal_adc_battery_mv(void)
{
    /* 2 * (acc / 16) * 5000 / 1024 = acc * 625 / 1024 */
    return (uint16_t)(((uint32_t)acc * 625u) >> 10);
}
