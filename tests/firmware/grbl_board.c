/*
 * grbl_board: an Arduino Uno running a GRBL firmware ELF in simavr, wired to a turntable.
 *
 * The board side of the firmware tests (tests/firmware/). What it models:
 *   - UART0 on a pseudo-terminal (simavr's uart_pty); the slave's path is printed as "pty <path>".
 *   - The Uno's auto-reset: the USB-serial chip's DTR line resets the AVR through a capacitor. Linux raises DTR when
 *     a program opens the port and drops it on the last close when the termios flag HUPCL is set (the default), so
 *     an open resets the board unless the previous close kept DTR up (HUPCL cleared). pyserial cannot set DTR on a
 *     pty, so the board watches the slave with inotify: an open while "DTR" is down resets the AVR, a last close with
 *     HUPCL set takes "DTR" down. After a reset the AVR is held for --boot-ms (the bootloader's wait) and whatever
 *     the host sent meanwhile is lost, as on the real board.
 *   - Steppers: a step counter per axis fed by the step pins (PD2/PD3/PD4, rising edge) and direction pins
 *     (PD5/PD6/PD7: high = negative, GRBL's convention with $3=0).
 *   - Switches on the limit pins (PB1 X, PB2 Y, PB4 Z with GRBL's default VARIABLE_SPINDLE; active low, GRBL's
 *     internal pull-ups with $5=0): X is a rotary table whose home flag closes the switch over a window of the turn;
 *     Y and Z (optional) are linear axes with a switch at the far positive end.
 *   - The control inputs (PC0-PC2 reset/hold/start, PC5 probe) held high (not pressed).
 *   - Real-time pacing: simulated cycles never run ahead of the wall clock at 16 MHz.
 *
 * simavr 1.6 work-arounds (each checked against the firmware's behaviour in the tests):
 *   - a CTC timer whose OCR is 0 never fires: GRBL writes OCR1A only inside the Timer1 compare ISR, so OCR1A is
 *     seeded with a small value after every reset (the real chip matches at once);
 *   - a TCNT0 written while Timer0 is stopped is lost when TCCR0B starts it: the last TCNT0 written is re-applied
 *     right after a TCCR0B write that starts the clock (else a step pulse lasts 128 us instead of $0);
 *   - input pins read low after avr_reset: every input is driven again after a reset;
 *   - uart_pty_stop can hang in pthread_join: the board exits without it.
 *
 * Commands on standard input (one per line), answers on standard output:
 *   pos                  -> "pos <x_steps> <y_steps> <z_steps> <resets>"
 *   save                 write the EEPROM to the --eeprom file -> "saved <path>"
 *   reset                -> the reset button (the same as a DTR reset)
 *   trip <x|y|z> <0|1>   force that axis's switch closed (1) or back to the model (0)
 *   quit                 exit
 *
 * Usage: grbl_board FIRMWARE.elf [--x-rev STEPS] [--x-flag START:WIDTH] [--x-start STEPS]
 *                                [--yz-switch STEPS] [--boot-ms MS] [--eeprom FILE]
 * --eeprom FILE: the EEPROM's content at power-up (when the file exists; 1024 bytes) and where `save` writes it. A
 * fresh 328p's EEPROM is blank: GRBL then prints error:7 and spends about two seconds writing its defaults (simavr
 * times each EEPROM byte at 3.4 ms, as the chip does), and a reset in that window leaves a half-written EEPROM; a board
 * started from a saved image behaves as one that was set up once and then used.
 */
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/inotify.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <simavr/avr_eeprom.h>
#include <simavr/avr_ioport.h>
#include <simavr/avr_uart.h>
#include <simavr/parts/uart_pty.h>
#include <simavr/sim_avr.h>
#include <simavr/sim_elf.h>
#include <simavr/sim_io.h>

DEFINE_FIFO(uint8_t, uart_pty_fifo);  // static accessors for uart_pty's fifos

#define F_CPU_HZ 16000000ULL
#define REG_TCCR0B 0x45
#define REG_TCNT0 0x46
#define REG_OCR1AL 0x88
#define REG_OCR1AH 0x89
#define OCR1A_SEED 64
#define N_AXES 3

static avr_t *avr;
static uart_pty_t uart;
static int slave_fd = -1;  // our own handle on the slave: termios (HUPCL) and flushing
static int notify_fd = -1;

typedef struct {
    long position;   // steps, + when the direction pin is low
    int dir_high;    // last direction pin level
    int step_high;   // last step pin level
    int forced;      // "trip": the switch held closed
    int closed;      // the level last driven: 1 = switch closed (pin low)
} axis_t;

static axis_t axes[N_AXES];
static long x_rev = 19200;       // steps per table revolution (200 steps x 16 microsteps x 6:1)
static long x_flag_start = 18900; // the home flag closes the X switch over [start, start + width) of the turn
static long x_flag_width = 107;
static long yz_switch = 0;        // Y/Z switch at this many steps (0: no Y/Z switches: their pins stay open)
static long boot_ms = 300;
static const char *eeprom_path = NULL;
#define EEPROM_SIZE 1024

static avr_irq_t *limit_irq[N_AXES];
static avr_irq_t *control_irq[4];  // PC0, PC1, PC2, PC5
static int dtr_up = 0;
static int hupcl = 1;  // the port's HUPCL as last seen while a client had it open
static int client_opens = 0;
static int resets = 0;
static uint8_t tcnt0_written = 0;
static int timer0_running = 0;
static uint64_t hold_until_cycle = 0;  // the AVR is held in reset (bootloader) until the wall clock passes this
static double hold_until_wall = 0;

static double wall_now(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + ts.tv_nsec * 1e-9;
}

static int switch_closed(int axis) {
    axis_t *a = &axes[axis];
    if (a->forced) return 1;
    if (axis == 0) {
        long angle = ((a->position % x_rev) + x_rev) % x_rev;
        return angle >= x_flag_start && angle < x_flag_start + x_flag_width;
    }
    return yz_switch > 0 && a->position >= yz_switch;
}

static void drive_pin(avr_irq_t *irq, int level, int force) {
    if (force) avr_raise_irq(irq, !level);  // the pin register was cleared: make the level an edge
    avr_raise_irq(irq, level);
}

static void update_switch(int axis, int force) {
    int closed = switch_closed(axis);
    if (closed != axes[axis].closed || force) {
        axes[axis].closed = closed;
        drive_pin(limit_irq[axis], closed ? 0 : 1, force);
    }
}

static void drive_inputs(void) {
    for (int i = 0; i < N_AXES; i++) update_switch(i, 1);
    for (int i = 0; i < 4; i++) drive_pin(control_irq[i], 1, 1);
}

static void on_step(struct avr_irq_t *irq, uint32_t value, void *param) {
    axis_t *a = &axes[(intptr_t)param];
    if (value && !a->step_high) a->position += a->dir_high ? -1 : 1;
    a->step_high = value != 0;
    update_switch((int)(intptr_t)param, 0);
}

static void on_dir(struct avr_irq_t *irq, uint32_t value, void *param) {
    axes[(intptr_t)param].dir_high = value != 0;
}

static void on_tcnt0(avr_t *avr_, avr_io_addr_t addr, uint8_t v, void *param) {
    tcnt0_written = v;
}

static void on_tccr0b(avr_t *avr_, avr_io_addr_t addr, uint8_t v, void *param) {
    int running = (v & 0x07) != 0;
    if (running && !timer0_running) avr_core_watch_write(avr, REG_TCNT0, tcnt0_written);  // the lost TCNT0
    timer0_running = running;
}

static void reset_board(void) {
    avr_reset(avr);
    resets++;
    timer0_running = 0;
    avr->data[REG_OCR1AL] = OCR1A_SEED;
    avr->data[REG_OCR1AH] = 0;
    drive_inputs();
    for (int i = 0; i < N_AXES; i++) axes[i].step_high = 0;
    hold_until_wall = wall_now() + boot_ms / 1000.0;
    hold_until_cycle = 1;
    printf("reset %d\n", resets);
}

static void end_boot_hold(void) {
    // Whatever the host sent while the bootloader ran never reached GRBL.
    tcflush(slave_fd, TCOFLUSH);
    while (!uart_pty_fifo_isempty(&uart.pty.out)) uart_pty_fifo_read(&uart.pty.out);
    hold_until_cycle = 0;
}

static void watch_port(void) {
    char buffer[4096] __attribute__((aligned(__alignof__(struct inotify_event))));
    ssize_t length = read(notify_fd, buffer, sizeof buffer);
    for (char *p = buffer; length > 0 && p < buffer + length;) {
        struct inotify_event *event = (struct inotify_event *)p;
        if (event->mask & IN_OPEN) {
            if (client_opens == 0) tcflush(slave_fd, TCIFLUSH);  // sent while the port was closed: dropped
            client_opens++;
            printf("open %d dtr %d\n", client_opens, dtr_up);
            if (!dtr_up) {
                dtr_up = 1;
                reset_board();
            }
        }
        if (event->mask & (IN_CLOSE_WRITE | IN_CLOSE_NOWRITE)) {
            if (client_opens > 0) client_opens--;
            // inotify reports the close after the fact (the next opener may already have changed the flags): the
            // kernel drops DTR by the HUPCL the port had while it was open, which the main loop keeps watching.
            if (client_opens == 0 && hupcl) dtr_up = 0;
            printf("close %d dtr %d\n", client_opens, dtr_up);
        }
        p += sizeof(struct inotify_event) + event->len;
    }
}

static uint8_t *eeprom_memory(void) {
    // simavr 1.6's EEPROM ioctls return -1 even when they worked, and some versions refuse a full-size copy; asked
    // for no bytes, GET hands out the EEPROM's own memory.
    avr_eeprom_desc_t desc = {.ee = NULL, .offset = 0, .size = 0};
    avr_ioctl(avr, AVR_IOCTL_EEPROM_GET, &desc);
    return desc.ee;
}

static int command(const char *line) {
    char what[16] = "";
    char axis = 0;
    int on = 0;
    if (sscanf(line, "%15s", what) != 1) return 1;
    if (!strcmp(what, "pos")) {
        printf("pos %ld %ld %ld %d\n", axes[0].position, axes[1].position, axes[2].position, resets);
    } else if (!strcmp(what, "reset")) {
        reset_board();
    } else if (!strcmp(what, "trip") && sscanf(line, "%*s %c %d", &axis, &on) == 2 && axis >= 'x' && axis <= 'z') {
        axes[axis - 'x'].forced = on != 0;
        update_switch(axis - 'x', 0);
        printf("trip %c %d\n", axis, on);
    } else if (!strcmp(what, "save") && eeprom_path) {
        uint8_t *memory = eeprom_memory();
        FILE *file = NULL;
        if (memory && (file = fopen(eeprom_path, "wb")) != NULL && fwrite(memory, 1, EEPROM_SIZE, file) == EEPROM_SIZE) {
            printf("saved %s\n", eeprom_path);
        } else {
            printf("error cannot save the EEPROM to %s\n", eeprom_path);
        }
        if (file) fclose(file);
    } else if (!strcmp(what, "quit")) {
        return 0;
    } else {
        printf("error unknown command %s\n", what);
    }
    return 1;
}

static int read_commands(void) {
    static char line[256];
    static size_t used = 0;
    ssize_t n = read(STDIN_FILENO, line + used, sizeof line - 1 - used);
    if (n == 0) return 0;  // standard input closed: the test is gone
    if (n < 0) return 1;
    used += (size_t)n;
    line[used] = 0;
    char *end;
    while ((end = strchr(line, '\n')) != NULL) {
        *end = 0;
        if (!command(line)) return 0;
        size_t rest = used - (size_t)(end + 1 - line);
        memmove(line, end + 1, rest);
        used = rest;
        line[used] = 0;
    }
    if (used == sizeof line - 1) used = 0;
    return 1;
}

static void parse_args(int argc, char **argv) {
    for (int i = 2; i < argc; i++) {
        if (!strcmp(argv[i], "--x-rev") && i + 1 < argc) {
            x_rev = atol(argv[++i]);
        } else if (!strcmp(argv[i], "--x-flag") && i + 1 < argc) {
            if (sscanf(argv[++i], "%ld:%ld", &x_flag_start, &x_flag_width) != 2) goto bad;
        } else if (!strcmp(argv[i], "--x-start") && i + 1 < argc) {
            axes[0].position = atol(argv[++i]);
        } else if (!strcmp(argv[i], "--yz-switch") && i + 1 < argc) {
            yz_switch = atol(argv[++i]);
        } else if (!strcmp(argv[i], "--eeprom") && i + 1 < argc) {
            eeprom_path = argv[++i];
        } else if (!strcmp(argv[i], "--boot-ms") && i + 1 < argc) {
            boot_ms = atol(argv[++i]);
        } else {
            goto bad;
        }
    }
    if (x_rev > 0) return;
bad:
    fprintf(stderr, "usage: %s FIRMWARE.elf [--x-rev STEPS] [--x-flag START:WIDTH] [--x-start STEPS] "
                    "[--yz-switch STEPS] [--boot-ms MS] [--eeprom FILE]\n", argv[0]);
    exit(2);
}

int main(int argc, char **argv) {
    if (argc < 2) parse_args(1, argv);
    parse_args(argc, argv);
    setvbuf(stdout, NULL, _IOLBF, 0);

    elf_firmware_t firmware;
    memset(&firmware, 0, sizeof firmware);
    if (elf_read_firmware(argv[1], &firmware) != 0) {
        fprintf(stderr, "grbl_board: cannot read the firmware ELF %s\n", argv[1]);
        return 1;
    }
    avr = avr_make_mcu_by_name("atmega328p");
    if (!avr) {
        fprintf(stderr, "grbl_board: simavr has no atmega328p\n");
        return 1;
    }
    avr_init(avr);
    avr->frequency = F_CPU_HZ;
    avr_load_firmware(avr, &firmware);
    avr->frequency = F_CPU_HZ;

    if (eeprom_path) {
        uint8_t image[EEPROM_SIZE];
        FILE *file = fopen(eeprom_path, "rb");
        uint8_t *memory = eeprom_memory();
        if (file && memory && fread(image, 1, EEPROM_SIZE, file) == EEPROM_SIZE) memcpy(memory, image, EEPROM_SIZE);
        if (file) fclose(file);
    }
    uart_pty_init(avr, &uart);
    uart_pty_connect(&uart, '0');

    for (int i = 0; i < N_AXES; i++) {
        avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), 2 + i), on_step, (void *)(intptr_t)i);
        avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), 5 + i), on_dir, (void *)(intptr_t)i);
    }
    limit_irq[0] = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 1);
    limit_irq[1] = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 2);
    limit_irq[2] = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 4);
    control_irq[0] = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('C'), 0);
    control_irq[1] = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('C'), 1);
    control_irq[2] = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('C'), 2);
    control_irq[3] = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('C'), 5);
    avr_register_io_write(avr, REG_TCNT0, on_tcnt0, NULL);
    avr_register_io_write(avr, REG_TCCR0B, on_tccr0b, NULL);

    slave_fd = open(uart.pty.slavename, O_RDWR | O_NOCTTY | O_NONBLOCK);
    notify_fd = inotify_init1(IN_NONBLOCK);
    if (slave_fd < 0 || notify_fd < 0 ||
        inotify_add_watch(notify_fd, uart.pty.slavename, IN_OPEN | IN_CLOSE_WRITE | IN_CLOSE_NOWRITE) < 0) {
        fprintf(stderr, "grbl_board: cannot watch %s: %s\n", uart.pty.slavename, strerror(errno));
        return 1;
    }
    struct termios tio;  // a USB serial port's default (the kernel's tty_std_termios): DTR drops on the last close
    tcgetattr(slave_fd, &tio);
    tio.c_cflag |= HUPCL;
    tcsetattr(slave_fd, TCSANOW, &tio);
    fcntl(STDIN_FILENO, F_SETFL, fcntl(STDIN_FILENO, F_GETFL) | O_NONBLOCK);

    reset_board();  // power-up: GRBL boots and prints its banner to a port nobody has open yet (lost)
    hold_until_cycle = 0;
    while (avr->cycle < F_CPU_HZ / 20) avr_run(avr);  // 50 ms
    usleep(20000);
    tcflush(slave_fd, TCIFLUSH);
    printf("pty %s\n", uart.pty.slavename);

    double wall_start = wall_now();
    uint64_t cycle_start = avr->cycle;
    uint64_t next_check = avr->cycle;
    for (;;) {
        if (avr->cycle >= next_check || hold_until_cycle) {
            // The port's HUPCL, read before looking for open/close events: taken only when none were pending, so
            // that it is the flag of the client that has the port now, never of one that opened after a close.
            struct termios tio;
            int seen = client_opens > 0 && tcgetattr(slave_fd, &tio) == 0 ? (tio.c_cflag & HUPCL) != 0 : -1;
            struct pollfd fds[2] = {{STDIN_FILENO, POLLIN, 0}, {notify_fd, POLLIN, 0}};
            int events = poll(fds, 2, 0) > 0 && (fds[1].revents & POLLIN);
            if (!events && seen >= 0) hupcl = seen;
            if (events) watch_port();
            if (fds[0].revents) {
                if ((fds[0].revents & (POLLIN | POLLHUP)) && !read_commands()) break;
            }
            if (client_opens == 0) tcflush(slave_fd, TCIFLUSH);  // nobody listens: the bytes are lost
            if (hold_until_cycle) {  // the bootloader: no instructions run, the clock is re-based afterwards
                if (wall_now() < hold_until_wall) {
                    usleep(1000);
                    continue;
                }
                end_boot_hold();
                wall_start = wall_now();
                cycle_start = avr->cycle;
            }
            double ahead = (double)(avr->cycle - cycle_start) / F_CPU_HZ - (wall_now() - wall_start);
            if (ahead > 0.0005) usleep((useconds_t)(ahead * 1e6));
            if (ahead < -0.5) {  // far behind (a loaded machine): do not try to catch up in a burst
                wall_start = wall_now();
                cycle_start = avr->cycle;
            }
            next_check = avr->cycle + F_CPU_HZ / 2000;  // every 0.5 ms of simulated time
        }
        int state = avr_run(avr);
        if (state == cpu_Done || state == cpu_Crashed) {
            fprintf(stderr, "grbl_board: the AVR stopped (state %d)\n", state);
            fflush(stdout);
            _exit(1);
        }
    }
    fflush(stdout);
    _exit(0);  // not uart_pty_stop: it can hang in pthread_join
}
