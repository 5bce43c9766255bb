/*
 * relief-ledsim: run the LED-controller firmware image in simavr, bridge its
 * UART0 to a pseudo-terminal and decode its outputs into the LED state.
 *
 *   relief-ledsim FIRMWARE.elf [--link PATH] [--mcu atmega328p] [--freq 16000000]
 *
 * stdout carries JSON lines (other lines, e.g. simavr's own messages, never
 * start with '{'):
 *   {"event":"ready","pty":"/dev/pts/N","link":"PATH"}
 *   {"event":"state","t_ms":..,"ring":[[g,r,b]x24],"strips":[4],"trigger":0|1,
 *    "trigger_pulses":n,"trigger_last_ms":x,"frames":n,"bad_bits":n,"bad_frames":n}
 * A state line is printed whenever the decoded state changes (checked every
 * simulated millisecond) and once after "ready".
 *
 * Decoding:
 *   - WS2812 data pin PB0: every high pulse is timed in CPU cycles; 0.25-0.55 us
 *     is a 0 bit, 0.65-0.95 us a 1 bit (WS2812B datasheet), anything else counts
 *     in bad_bits. A low gap > 50 us latches the frame: 24 bits per LED, GRB,
 *     MSB first; a frame whose bit count is not a whole number of LEDs counts
 *     in bad_frames and is not applied.
 *   - Strips: Timer0/Timer2 fast-PWM registers (OCRnx, COMnx1 bits, DDR/PORT):
 *     level = OCR when the compare output drives the pin, else 255/0 from PORT.
 *   - Camera trigger PB1: pulses counted, width of the last one in ms.
 * The simulation is throttled to real time (it never runs ahead of the wall
 * clock), so the firmware's millisecond timers match the host's.
 *
 * --link PATH makes PATH a symlink to the pty (replaced atomically), a stable
 * name across restarts like /dev/serial/by-id/... for a real board.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include "avr_ioport.h"
#include "sim_avr.h"
#include "sim_elf.h"
#include "sim_irq.h"
#include "uart_pty.h"

#define RING 24
#define STRIPS 4

/* ATmega328P data-space addresses (datasheet, "Register Summary") */
#define A_DDRB 0x24
#define A_PORTB 0x25
#define A_DDRD 0x2A
#define A_PORTD 0x2B
#define A_TCCR0A 0x44
#define A_OCR0A 0x47
#define A_OCR0B 0x48
#define A_TCCR2A 0xB0
#define A_OCR2A 0xB3
#define A_OCR2B 0xB4

typedef struct {
    uint8_t ring[RING][3]; /* G, R, B as sent on the wire */
    uint8_t strips[STRIPS];
    uint8_t trigger;
    uint32_t trigger_pulses;
    double trigger_last_ms;
    uint32_t frames, bad_bits, bad_frames;
} led_state_t;

static avr_t *g_avr;
static led_state_t g_state, g_printed;
static int g_printed_once;

/* WS2812 decoder */
static uint32_t g_ws_level;
static avr_cycle_count_t g_ws_rise;
static uint8_t g_ws_bytes[RING * 3];
static uint32_t g_ws_nbits;
static uint8_t g_ws_overflow;

/* trigger decoder */
static uint32_t g_trig_level;
static avr_cycle_count_t g_trig_rise;

static struct timespec g_wall0;
static const char *g_link;

static double cycles_to_us(avr_cycle_count_t c) { return (double)c * 1e6 / (double)g_avr->frequency; }

static avr_cycle_count_t ws_latch(avr_t *avr, avr_cycle_count_t when, void *param)
{
    (void)avr; (void)when; (void)param;
    if (g_ws_nbits == 0) return 0;
    if (g_ws_overflow || g_ws_nbits % 24u != 0) {
        g_state.bad_frames++;
    } else {
        memcpy(g_state.ring, g_ws_bytes, g_ws_nbits / 8u);
        g_state.frames++;
    }
    g_ws_nbits = 0;
    g_ws_overflow = 0;
    memset(g_ws_bytes, 0, sizeof g_ws_bytes);
    return 0;
}

static void ws_pin(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq; (void)param;
    value = value ? 1 : 0;
    if (value == g_ws_level) return;
    g_ws_level = value;
    if (value) {
        g_ws_rise = g_avr->cycle;
        avr_cycle_timer_cancel(g_avr, ws_latch, NULL);
        return;
    }
    double high_us = cycles_to_us(g_avr->cycle - g_ws_rise);
    int bit;
    if (high_us >= 0.25 && high_us <= 0.55) bit = 0;
    else if (high_us >= 0.65 && high_us <= 0.95) bit = 1;
    else { g_state.bad_bits++; bit = high_us > 0.6; }
    if (g_ws_nbits < RING * 24u) {
        if (bit) g_ws_bytes[g_ws_nbits / 8u] |= (uint8_t)(0x80u >> (g_ws_nbits % 8u));
        g_ws_nbits++;
    } else {
        g_ws_overflow = 1;
    }
    avr_cycle_timer_register_usec(g_avr, 50, ws_latch, NULL);
}

static void trig_pin(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq; (void)param;
    value = value ? 1 : 0;
    if (value == g_trig_level) return;
    g_trig_level = value;
    g_state.trigger = (uint8_t)value;
    if (value) {
        g_trig_rise = g_avr->cycle;
    } else {
        g_state.trigger_pulses++;
        g_state.trigger_last_ms = cycles_to_us(g_avr->cycle - g_trig_rise) / 1000.0;
    }
}

static uint8_t pwm_level(uint8_t tccr, uint8_t com1_bit, uint8_t ocr, uint8_t ddr, uint8_t port, uint8_t pin)
{
    uint8_t *d = g_avr->data;
    if (!(d[ddr] & (1u << pin))) return 0;                  /* not an output */
    if (d[tccr] & (1u << com1_bit))                          /* compare output drives the pin */
        return (d[tccr] & (1u << (com1_bit - 1))) ? (uint8_t)(255u - d[ocr]) : d[ocr];
    return (d[port] & (1u << pin)) ? 255 : 0;
}

static void print_state(void)
{
    printf("{\"event\":\"state\",\"t_ms\":%.3f,\"ring\":[", cycles_to_us(g_avr->cycle) / 1000.0);
    for (int i = 0; i < RING; i++)
        printf("%s[%u,%u,%u]", i ? "," : "", g_state.ring[i][0], g_state.ring[i][1], g_state.ring[i][2]);
    printf("],\"strips\":[%u,%u,%u,%u],\"trigger\":%u,\"trigger_pulses\":%u,\"trigger_last_ms\":%.3f,"
           "\"frames\":%u,\"bad_bits\":%u,\"bad_frames\":%u}\n",
           g_state.strips[0], g_state.strips[1], g_state.strips[2], g_state.strips[3], g_state.trigger,
           g_state.trigger_pulses, g_state.trigger_last_ms, g_state.frames, g_state.bad_bits,
           g_state.bad_frames);
    fflush(stdout);
}

/* Sleep while the simulation is ahead of the wall clock. */
static void throttle(avr_t *avr)
{
    static avr_cycle_count_t last;
    if (avr->cycle - last < avr->frequency / 5000u)
        return; /* look at the clock at most every 200 simulated us */
    last = avr->cycle;
    struct timespec now;
    clock_gettime(CLOCK_MONOTONIC, &now);
    double wall_us = (double)(now.tv_sec - g_wall0.tv_sec) * 1e6 + (double)(now.tv_nsec - g_wall0.tv_nsec) / 1e3;
    double ahead_us = cycles_to_us(avr->cycle) - wall_us;
    if (ahead_us > 200.0) {
        struct timespec ts = {(time_t)(ahead_us / 1e6), (long)(ahead_us * 1000.0) % 1000000000L};
        nanosleep(&ts, NULL);
    }
}

/* Replaces simavr's "raw" sleep, which sleeps the whole simulated idle time
 * on top of any lag: idle time is skipped, then paced by throttle(). */
static void on_sleep(avr_t *avr, avr_cycle_count_t how_long)
{
    (void)how_long;
    throttle(avr);
}

/* Every simulated millisecond: sample the PWM registers, publish changes,
 * and keep the simulation in step with the wall clock. */
static avr_cycle_count_t every_ms(avr_t *avr, avr_cycle_count_t when, void *param)
{
    (void)param;
    g_state.strips[0] = pwm_level(A_TCCR0A, 7, A_OCR0A, A_DDRD, A_PORTD, 6);
    g_state.strips[1] = pwm_level(A_TCCR0A, 5, A_OCR0B, A_DDRD, A_PORTD, 5);
    g_state.strips[2] = pwm_level(A_TCCR2A, 7, A_OCR2A, A_DDRB, A_PORTB, 3);
    g_state.strips[3] = pwm_level(A_TCCR2A, 5, A_OCR2B, A_DDRD, A_PORTD, 3);
    if (!g_printed_once || memcmp(&g_state, &g_printed, sizeof g_state) != 0) {
        print_state();
        g_printed = g_state;
        g_printed_once = 1;
    }
    throttle(avr);
    return when + avr->frequency / 1000u;
}

static void on_signal(int sig)
{
    if (g_link) unlink(g_link);
    signal(sig, SIG_DFL);
    raise(sig);
}

static int make_link(const char *target, const char *link)
{
    char tmp[4096];
    snprintf(tmp, sizeof tmp, "%s.tmp%d", link, (int)getpid());
    unlink(tmp);
    if (symlink(target, tmp) != 0 || rename(tmp, link) != 0) {
        fprintf(stderr, "relief-ledsim: cannot create link %s: %s\n", link, strerror(errno));
        return -1;
    }
    return 0;
}

static void usage(void)
{
    fprintf(stderr, "usage: relief-ledsim FIRMWARE.elf [--link PATH] [--mcu NAME] [--freq HZ]\n");
    exit(2);
}

int main(int argc, char **argv)
{
    const char *elf = NULL, *mcu = "atmega328p";
    unsigned long freq = 16000000ul;
    for (int i = 1; i < argc; i++) {
        if (!strcmp(argv[i], "--link") && i + 1 < argc) g_link = argv[++i];
        else if (!strcmp(argv[i], "--mcu") && i + 1 < argc) mcu = argv[++i];
        else if (!strcmp(argv[i], "--freq") && i + 1 < argc) freq = strtoul(argv[++i], NULL, 10);
        else if (argv[i][0] == '-' || elf) usage();
        else elf = argv[i];
    }
    if (!elf || freq == 0) usage();

    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(elf, &fw) != 0) {
        fprintf(stderr, "relief-ledsim: cannot read firmware %s\n", elf);
        return 1;
    }
    snprintf(fw.mmcu, sizeof fw.mmcu, "%s", mcu);
    fw.frequency = (uint32_t)freq;
    g_avr = avr_make_mcu_by_name(fw.mmcu);
    if (!g_avr) {
        fprintf(stderr, "relief-ledsim: unknown MCU %s\n", mcu);
        return 1;
    }
    avr_init(g_avr);
    avr_load_firmware(g_avr, &fw);
    g_avr->sleep = on_sleep;

    static uart_pty_t pty;
    uart_pty_init(g_avr, &pty);
    uart_pty_connect(&pty, '0');

    avr_irq_register_notify(avr_io_getirq(g_avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 0), ws_pin, NULL);
    avr_irq_register_notify(avr_io_getirq(g_avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 1), trig_pin, NULL);

    signal(SIGTERM, on_signal);
    signal(SIGINT, on_signal);
    if (g_link && make_link(pty.pty.slavename, g_link) != 0) return 1;
    printf("{\"event\":\"ready\",\"pty\":\"%s\",\"link\":\"%s\",\"mcu\":\"%s\",\"freq\":%lu}\n",
           pty.pty.slavename, g_link ? g_link : "", mcu, freq);
    fflush(stdout);

    clock_gettime(CLOCK_MONOTONIC, &g_wall0);
    avr_cycle_timer_register(g_avr, g_avr->frequency / 1000u, every_ms, NULL);
    int state = cpu_Running;
    while (state != cpu_Done && state != cpu_Crashed)
        state = avr_run(g_avr);
    fprintf(stderr, "relief-ledsim: simulation ended (state %d)\n", state);
    uart_pty_stop(&pty);
    if (g_link) unlink(g_link);
    return state == cpu_Done ? 0 : 1;
}
