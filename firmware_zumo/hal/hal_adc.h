/*
 * hal_adc: battery voltage on ADC6 (PF6, through a /2 divider), AVCC reference. Claims the ADC
 * (no interrupt) and pin PF6. Polled from the main loop: read a finished conversion, start the
 * next; never waits. V_bat = 2 * raw * 5000 mV / 1024, averaged over ~16 conversions.
 */
#ifndef HAL_ADC_H
#define HAL_ADC_H

#include <stdint.h>

void hal_adc_init(void);
void hal_adc_poll(void);
uint16_t hal_adc_battery_mv(void);

#endif /* HAL_ADC_H */
