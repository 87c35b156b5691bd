/* A PCA9685 (16-channel I2C PWM driver) for simavr: enough of the chip for the ATmega328P build
 * (registers, auto-increment, sleep and prescaler rules, update on STOP), logging every change
 * of an output's pulse so the tests can read the widths the board would send to its servos. */
#ifndef PCA9685_SIM_H
#define PCA9685_SIM_H

#include <stdint.h>
#include <stdio.h>

#include "sim_avr.h"
#include "sim_irq.h"

typedef struct {
    avr_t *avr;
    avr_irq_t *irq;
    FILE *log;
    uint8_t address; /* 8-bit form: 7-bit address << 1 */
    uint8_t selected, first, ptr;
    uint8_t reg[256];
    uint32_t width_ns[16]; /* what each output sends now; 0 = nothing */
} pca9685_t;

/* Attach a PCA9685 at 7-bit address `address` to the AVR's TWI; changes go to `log` as
 * "P <cycle> <channel> <width_ns> <period_ns>". */
void pca9685_attach(pca9685_t *p, avr_t *avr, uint8_t address, FILE *log);

#endif
