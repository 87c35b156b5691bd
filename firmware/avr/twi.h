/* A small blocking I2C (TWI) master for the ATmega328P build's PCA9685: writes only, with a
 * bounded wait so a missing or stuck device is reported instead of hanging the firmware. */
#ifndef TWI_H
#define TWI_H

#include <stdint.h>

void twi_init(void); /* 400 kHz */
/* START, address+W, `reg`, n data bytes, STOP; 0 when every byte was acknowledged. */
uint8_t twi_write(uint8_t address7, uint8_t reg, const uint8_t *data, uint8_t n);

#endif
