/* The simulated board for the tests: runs the bridge's AVR binary in simavr at real time, puts
 * its USART0 on a pseudo-terminal where dynamixel_sdk can open it, and
 * logs what a scope on the servo pins would see, in AVR cycles (16 per µs), deterministic:
 *   E <cycle> <channel> <0|1>                    a PWM pin changed (timer outputs)
 *   P <cycle> <channel> <width_ns> <period_ns>   a PCA9685 output changed (ATmega328P build)
 *   R <cycle> <byte>                             a byte from the host reached the UART
 *   T <cycle> <byte>                             the UART sent a byte to the host
 *   S <cycle>                                    simulated time goes on (every 10 ms)
 * (the standalone show's cue output is logged as an E line of channel 31)
 * Usage: simboard --mcu atmega2560|atmega328p --elf FILE [--eeprom FILE] [--log FILE]
 *                 [--link PATH] [--no-pca] [--show FILE.hex] [--trigger MS]...
 * --show writes an Intel HEX file into the flash over the firmware, as `avrdude -D` would (a
 * standalone show, firmware/core/show.h); each --trigger pulls the show's trigger pin low for
 * 200 ms from that simulated millisecond on (it is high otherwise, as its pull-up holds it).
 * The EEPROM file is loaded at start and written at exit (SIGTERM/SIGINT): a power cycle.
 * At exit it also says how much RAM the stack never reached (RAM is painted before the AVR starts;
 * the longest run of paint left is the gap between .bss and the deepest the stack went).
 *
 * The pty is served from the simulation's own thread, with the UART's XON/XOFF: simavr's uart_pty
 * part (a thread between two 512-byte FIFOs) was tried first and, on a loaded machine, now and then
 * stopped passing the host's bytes on while the AVR sat idle waiting for them. */
#include <errno.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "avr_eeprom.h"
#include "avr_extint.h"
#include "avr_ioport.h"
#include "avr_timer.h"
#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_elf.h"
#include "sim_hex.h"
#include "sim_time.h"
#include <fcntl.h>
#include <pty.h>
#include <termios.h>

#include "pca9685.h"

typedef struct {
    char port;
    uint8_t bit;
} pin_t;

/* The PWM pins, in channel order (firmware/avr/pwm_m2560.c, pwm_m328p.c). */
static const pin_t mega_pins[] = {{'E', 4}, {'E', 5}, {'E', 3}, {'H', 3}, {'H', 4}, {'H', 5},
                                  {'B', 5}, {'B', 6}, {'B', 7}, {'L', 5}, {'L', 4}, {'L', 3}};
static const pin_t uno_pins[] = {{'B', 1}, {'B', 2}};
#define UNO_FIRST_DIRECT 16
/* The standalone show's trigger input and cue output (firmware/avr/common.c): D22, D23 on the Mega,
 * D2, D3 on the Uno. */
static const pin_t mega_show[2] = {{'A', 0}, {'A', 1}}, uno_show[2] = {{'D', 2}, {'D', 3}};
#define CUE_CHANNEL 31
#define TRIGGER_MS 200

static avr_t *avr;
static FILE *logf;
static volatile sig_atomic_t stop;
static uint8_t level[32];
static int pty_master = -1;
static char pty_name[128];
static uint8_t uart_xon;                      /* the UART has room for more input */
static uint8_t pending[512];                  /* read from the pty, not yet taken by the UART */
static size_t pending_len, pending_done;
static avr_irq_t *uart_in;
static pca9685_t pca;

static void on_signal(int sig)
{
    (void)sig;
    stop = 1;
}

static void pin_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    int ch = (int)(intptr_t)param;
    uint8_t v = (uint8_t)(value & 1);
    if (v == level[ch])
        return;
    level[ch] = v;
    fprintf(logf, "E %llu %d %u\n", (unsigned long long)avr->cycle, ch, v);
}

/* The bytes themselves are logged so that the packets can be decoded with their times. */
static void rx_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    fprintf(logf, "R %llu %u\n", (unsigned long long)avr->cycle, (unsigned)(value & 0xFF));
}

static void tx_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    fprintf(logf, "T %llu %u\n", (unsigned long long)avr->cycle, (unsigned)(value & 0xFF));
}

static avr_irq_t *trigger_in;

/* A --trigger: the pin low now, high again TRIGGER_MS later. `param` is 2k + 1 for press k, 2k + 2
 * for its release (simavr keeps one timer per callback and parameter). */
static avr_cycle_count_t trigger_timer(avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)a;
    (void)when;
    avr_raise_irq(trigger_in, ((intptr_t)param & 1) == 0);
    return 0;
}

/* --show: the HEX file's bytes into the flash at their addresses, over what the ELF put there. */
static int load_show(const char *path)
{
    ihex_chunk_p chunks = NULL;
    int n = read_ihex_chunks(path, &chunks);
    if (n <= 0)
        return -1;
    int bad = 0;
    for (int i = 0; i < n; i++) {
        if ((uint64_t)chunks[i].baseaddr + chunks[i].size > (uint64_t)avr->flashend + 1)
            bad = 1;
        else
            memcpy(avr->flash + chunks[i].baseaddr, chunks[i].data, chunks[i].size);
    }
    free_ihex_chunks(chunks);
    return bad ? -1 : 0;
}

static avr_cycle_count_t flush_timer(avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)param;
    fprintf(logf, "S %llu\n", (unsigned long long)when);
    fflush(logf);
    return when + avr_usec_to_cycles(a, 10000);
}

/* A byte the AVR sent: straight to the host (the pty's buffer holds far more than a reply). */
static void pty_out_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    uint8_t b = (uint8_t)value;
    while (write(pty_master, &b, 1) < 0 && errno == EAGAIN)
        usleep(100); /* the host is not reading: wait for it, as a USB adapter's buffer would */
}

static void xon_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    if (value)
        uart_xon = 1;
}

static void xoff_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    if (value)
        uart_xon = 0;
}

/* Every 100 µs of simulated time: the host's bytes into the UART while it has room, and the
 * simulation held back to the wall clock (simavr's sleep only does so while the AVR idles, so a
 * burst of work, a long reply, would otherwise go out faster than the wire could carry it). */
static avr_cycle_count_t pty_in_timer(avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)param;
    uint64_t sim_ns = avr_cycles_to_nsec(a, when), wall_ns = avr_get_time_stamp(a);
    if (sim_ns > wall_ns + 100000)
        usleep((useconds_t)((sim_ns - wall_ns) / 1000));
    if (pending_done == pending_len) {
        ssize_t n = read(pty_master, pending, sizeof pending);
        pending_len = n > 0 ? (size_t)n : 0;
        pending_done = 0;
    }
    while (uart_xon && pending_done < pending_len)
        avr_raise_irq(uart_in, pending[pending_done++]);
    return when + avr_usec_to_cycles(a, 100);
}

static int pty_open(void)
{
    int slave;
    if (openpty(&pty_master, &slave, pty_name, NULL, NULL) < 0)
        return -1;
    struct termios tio;
    tcgetattr(pty_master, &tio);
    cfmakeraw(&tio);
    tcsetattr(pty_master, TCSANOW, &tio);
    fcntl(pty_master, F_SETFL, fcntl(pty_master, F_GETFL) | O_NONBLOCK);
    /* `slave` stays open: a host that closes and reopens the port finds the line as it left it */
    return 0;
}

static void pty_connect(void)
{
    uint32_t flags = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~AVR_UART_FLAG_STDIO; /* binary data, not text to print */
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), pty_out_hook, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), xon_hook, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF), xoff_hook, NULL);
    avr_cycle_timer_register_usec(avr, 100, pty_in_timer, NULL);
}

#define PAINT 0xA5

static void paint_ram(void)
{
    memset(avr->data + avr->ioend + 1, PAINT, (size_t)(avr->ramend - avr->ioend));
}

static unsigned never_used(void)
{
    unsigned best = 0, run = 0;
    for (unsigned a = avr->ioend + 1u; a <= avr->ramend; a++) {
        run = avr->data[a] == PAINT ? run + 1 : 0;
        best = run > best ? run : best;
    }
    return best;
}

static int die(const char *what)
{
    fprintf(stderr, "simboard: %s\n", what);
    return 2;
}

int main(int argc, char **argv)
{
    const char *mcu = NULL, *elf = NULL, *eeprom = NULL, *logpath = NULL, *link = NULL, *show = NULL;
    int with_pca = 1, n_triggers = 0;
    long triggers_ms[8];
    for (int i = 1; i < argc; i++) {
        if (!strcmp(argv[i], "--mcu") && i + 1 < argc) mcu = argv[++i];
        else if (!strcmp(argv[i], "--elf") && i + 1 < argc) elf = argv[++i];
        else if (!strcmp(argv[i], "--eeprom") && i + 1 < argc) eeprom = argv[++i];
        else if (!strcmp(argv[i], "--log") && i + 1 < argc) logpath = argv[++i];
        else if (!strcmp(argv[i], "--link") && i + 1 < argc) link = argv[++i];
        else if (!strcmp(argv[i], "--no-pca")) with_pca = 0;
        else if (!strcmp(argv[i], "--show") && i + 1 < argc) show = argv[++i];
        else if (!strcmp(argv[i], "--trigger") && i + 1 < argc && n_triggers < 8) triggers_ms[n_triggers++] = atol(argv[++i]);
        else {
            fprintf(stderr, "simboard: unknown argument %s; usage: simboard --mcu atmega2560|atmega328p "
                            "--elf FILE [--eeprom FILE] [--log FILE] [--link PATH] [--no-pca] [--show FILE.hex] "
                            "[--trigger MS]... (at most 8)\n", argv[i]);
            return 2;
        }
    }
    if (!mcu || !elf)
        return die("--mcu and --elf are required");
    int mega = !strcmp(mcu, "atmega2560");
    if (!mega && strcmp(mcu, "atmega328p"))
        return die("--mcu must be atmega2560 or atmega328p");

    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(elf, &fw) != 0)
        return die("cannot read the firmware ELF");
    avr = avr_make_mcu_by_name(mcu);
    if (!avr)
        return die("simavr does not know this MCU");
    avr_init(avr);
    avr->log = LOG_WARNING;
    avr_load_firmware(avr, &fw);
    if (show && load_show(show) != 0)
        return die("cannot load the --show HEX file into the flash (missing, malformed, or past the flash's end)");
    avr->frequency = 16000000;
    paint_ram();

    logf = logpath ? fopen(logpath, "w") : fopen("/dev/null", "w");
    if (!logf)
        return die("cannot open the log file");

    uint8_t ee[4096];
    uint32_t ee_size = mega ? 4096 : 1024;
    if (eeprom) {
        FILE *f = fopen(eeprom, "rb");
        if (f) {
            size_t n = fread(ee, 1, ee_size, f);
            fclose(f);
            if (n == ee_size) {
                avr_eeprom_desc_t d = {.ee = ee, .offset = 0, .size = ee_size};
                avr_ioctl(avr, AVR_IOCTL_EEPROM_SET, &d);
            }
        } else {
            memset(ee, 0xFF, sizeof ee); /* a new chip: erased */
            avr_eeprom_desc_t d = {.ee = ee, .offset = 0, .size = ee_size};
            avr_ioctl(avr, AVR_IOCTL_EEPROM_SET, &d);
        }
    }

    /* simavr polls a low INTn pin every cycle (level trigger) even with the interrupt off; D2, D3
     * are INT4, INT5 on the Mega. Nothing here uses external interrupts: treat them as edges. */
    for (uint8_t i = 0; i < 8; i++)
        avr_extint_set_strict_lvl_trig(avr, i, 0);

    /* simavr 1.6 gives the ATmega328P's Timer1 mode 14 as phase-correct PWM; the datasheet says fast
     * PWM with TOP = ICR1 (as simavr has it for the ATmega2560). Correct the model, not the firmware. */
    for (avr_io_t *io = avr->io_port; io; io = io->next)
        if (!strcmp(io->kind, "timer") && ((avr_timer_t *)io)->name == '1')
            ((avr_timer_t *)io)->wgm_op[14] = (avr_timer_wgm_t)AVR_TIMER_WGM_ICFASTPWM();

    const pin_t *pins = mega ? mega_pins : uno_pins;
    int n_pins = mega ? 12 : 2, first = mega ? 0 : UNO_FIRST_DIRECT;
    for (int i = 0; i < n_pins; i++)
        avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(pins[i].port), pins[i].bit), pin_hook,
                                (void *)(intptr_t)(first + i));
    if (!mega && with_pca)
        pca9685_attach(&pca, avr, 0x40, logf);
    const pin_t *show_pins = mega ? mega_show : uno_show;
    trigger_in = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(show_pins[0].port), show_pins[0].bit);
    avr_raise_irq(trigger_in, 1); /* released: its pull-up */
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(show_pins[1].port), show_pins[1].bit), pin_hook,
                            (void *)(intptr_t)CUE_CHANNEL);
    for (int i = 0; i < n_triggers; i++) {
        avr_cycle_timer_register_usec(avr, (uint32_t)(triggers_ms[i] * 1000), trigger_timer, (void *)(intptr_t)(2 * i + 1));
        avr_cycle_timer_register_usec(avr, (uint32_t)((triggers_ms[i] + TRIGGER_MS) * 1000), trigger_timer,
                                      (void *)(intptr_t)(2 * i + 2));
    }
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT), rx_hook, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), tx_hook, NULL);
    avr_cycle_timer_register_usec(avr, 10000, flush_timer, NULL);

    if (pty_open() != 0)
        return die("cannot open a pseudo-terminal");
    pty_connect();
    signal(SIGTERM, on_signal);
    signal(SIGINT, on_signal);
    if (link) {
        unlink(link);
        if (symlink(pty_name, link) != 0)
            return die("cannot create the --link symlink");
    }
    printf("pty %s\n", pty_name);
    fflush(stdout);

    avr_get_time_stamp(avr); /* simavr's sleep keeps simulated time with the wall clock from here */
    int state = cpu_Running;
    while (!stop && state != cpu_Done && state != cpu_Crashed)
        state = avr_run(avr);

    fflush(logf);
    if (eeprom) {
        avr_eeprom_desc_t d = {.ee = ee, .offset = 0, .size = ee_size};
        avr_ioctl(avr, AVR_IOCTL_EEPROM_GET, &d);
        FILE *f = fopen(eeprom, "wb");
        if (!f || fwrite(ee, 1, ee_size, f) != ee_size)
            return die("cannot write the EEPROM file");
        fclose(f);
    }
    if (link)
        unlink(link);
    fprintf(stderr, "simboard: stopped at %.3f s simulated%s; stack: %u bytes of RAM never used\n",
            (double)avr->cycle / avr->frequency, state == cpu_Crashed ? " (the AVR crashed)" : "", never_used());
    return state == cpu_Crashed ? 1 : 0;
}
