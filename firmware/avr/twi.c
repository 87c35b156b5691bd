/* I2C master writes on the ATmega328P's TWI (see twi.h); status codes from the datasheet. */
#include "twi.h"

#include <avr/io.h>

#define START_SENT 0x08
#define SLA_W_ACK 0x18
#define DATA_ACK 0x28

void twi_init(void)
{
    TWSR = 0;                     /* prescaler 1 */
    TWBR = (F_CPU / 400000 - 16) / 2; /* 12 at 16 MHz: 400 kHz */
    TWCR = 1 << TWEN;
}

/* Wait for the current step; 0 when it ended with `expect` (or `also`). About 25 ms at most. */
static uint8_t step2(uint8_t expect, uint8_t also)
{
    uint16_t n = 0;
    while (!(TWCR & (1 << TWINT)))
        if (++n == 0)
            return 1;
    uint8_t status = TWSR & 0xF8;
    return status != expect && status != also;
}

static uint8_t step(uint8_t expect)
{
    return step2(expect, expect);
}

static uint8_t send(uint8_t byte, uint8_t expect)
{
    TWDR = byte;
    TWCR = (1 << TWINT) | (1 << TWEN);
    return step(expect);
}

uint8_t twi_write(uint8_t address7, uint8_t reg, const uint8_t *data, uint8_t n)
{
    uint8_t fail;
    TWCR = (1 << TWINT) | (1 << TWSTA) | (1 << TWEN);
    fail = step(START_SENT);
    if (!fail) {
        TWDR = (uint8_t)(address7 << 1);
        TWCR = (1 << TWINT) | (1 << TWEN);
        /* the chip answers SLA_W_ACK; simavr 1.6 reports an acknowledged address as DATA_ACK */
        fail = step2(SLA_W_ACK, DATA_ACK);
    }
    fail = fail || send(reg, DATA_ACK);
    for (uint8_t i = 0; i < n && !fail; i++)
        fail = send(data[i], DATA_ACK);
    TWCR = (1 << TWINT) | (1 << TWSTO) | (1 << TWEN);
    return fail;
}
