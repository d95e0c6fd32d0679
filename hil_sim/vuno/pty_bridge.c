#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <termios.h>
#include <unistd.h>
#include "avr_uart.h"
#include "pty_bridge.h"
#include "uart_line.h"

/* ATmega328P UART0 data addresses. */
#define UCSR0A 0xC0
#define UCSR0B 0xC1
#define UBRR0L 0xC4
#define UBRR0H 0xC5

long pty_bridge_firmware_baud(avr_t *avr)
{
	if (!(avr->data[UCSR0B] & (1 << 4))) /* RXEN0: TXEN is set at reset in simavr 1.6, RXEN is not */
		return 0;
	unsigned ubrr = avr->data[UBRR0L] | ((avr->data[UBRR0H] & 0x0f) << 8);
	unsigned div = (avr->data[UCSR0A] & (1 << 1)) ? 8 : 16; /* U2X0 */
	return (long)(avr->frequency / (div * (ubrr + 1UL)));
}

static long speed_to_baud(speed_t s)
{
	static const struct { speed_t s; long b; } map[] = {
		{B50, 50}, {B75, 75}, {B110, 110}, {B134, 134}, {B150, 150}, {B200, 200}, {B300, 300},
		{B600, 600}, {B1200, 1200}, {B1800, 1800}, {B2400, 2400}, {B4800, 4800}, {B9600, 9600},
		{B19200, 19200}, {B38400, 38400}, {B57600, 57600}, {B115200, 115200}, {B230400, 230400},
		{B460800, 460800}, {B500000, 500000}, {B576000, 576000}, {B921600, 921600},
		{B1000000, 1000000}, {B1152000, 1152000}, {B1500000, 1500000}, {B2000000, 2000000},
	};
	for (size_t i = 0; i < sizeof(map) / sizeof(map[0]); i++)
		if (map[i].s == s)
			return map[i].b;
	return 0;
}

static void uart_out_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq;
	pty_bridge_t *b = (pty_bridge_t *)param;
	if (b->channel) {
		if (b->ch_out_len < sizeof(b->ch_out))
			b->ch_out[b->ch_out_len++] = (uint8_t)value;
		else
			b->ch_dropped++;
		if ((uint8_t)value == 0) {
			b->ch_delim_total++;
			if (b->ch_delims < sizeof(b->ch_delim_cycle) / sizeof(b->ch_delim_cycle[0]))
				b->ch_delim_cycle[b->ch_delims++] = b->clock ? b->clock() : b->avr->cycle;
		}
		return;
	}
	if (b->tap) {
		if (b->tap_out_len < sizeof(b->tap_out))
			b->tap_out[b->tap_out_len++] = (uint8_t)value;
		else
			b->tap_dropped++;
	}
	/* A real UNO's USB bridge drops what the AVR sends while no program has the port open; so do we,
	 * so that the next client never reads stale output. */
	if (!b->connected || b->out_len >= sizeof(b->out)) {
		b->bytes_dropped++;
		return;
	}
	b->out[b->out_len++] = (uint8_t)value;
}

int pty_bridge_open(pty_bridge_t *b, avr_t *avr, const char *link_path)
{
	memset(b, 0, sizeof(*b));
	b->avr = avr;
	b->master = posix_openpt(O_RDWR | O_NOCTTY | O_NONBLOCK);
	if (b->master < 0 || grantpt(b->master) || unlockpt(b->master)) {
		perror("vuno: posix_openpt");
		return -1;
	}
	const char *name = ptsname(b->master);
	if (!name) {
		perror("vuno: ptsname");
		return -1;
	}
	snprintf(b->slave_path, sizeof(b->slave_path), "%s", name);
	/* The master reports POLLHUP only once a slave has been opened and closed again: do that once here,
	 * so that "no POLLHUP" means "a client has the port open" from the start. */
	int sfd = open(b->slave_path, O_RDWR | O_NOCTTY);
	if (sfd >= 0)
		close(sfd);
	/* Raw mode from the start (the line discipline's settings are shared by both sides): a cooked
	 * pty would echo the firmware's output back into its own input before a client sets raw mode. HUPCL
	 * on, as a real serial port starts (a pty's default has it off): a client that keeps it drops DTR
	 * when it closes. */
	struct termios t;
	if (tcgetattr(b->master, &t) == 0) {
		cfmakeraw(&t);
		t.c_cflag |= HUPCL;
		cfsetispeed(&t, B115200);
		cfsetospeed(&t, B115200);
		tcsetattr(b->master, TCSANOW, &t);
	}
	b->hupcl_at_close = 1;
	if (link_path && *link_path) {
		struct stat st;
		if (lstat(link_path, &st) == 0) {
			if (!S_ISLNK(st.st_mode)) {
				fprintf(stderr, "vuno: --pty %s exists and is not a symlink; refusing to replace it\n", link_path);
				return -1;
			}
			unlink(link_path);
		}
		if (symlink(b->slave_path, link_path)) {
			fprintf(stderr, "vuno: cannot create symlink %s: %s\n", link_path, strerror(errno));
			return -1;
		}
		snprintf(b->link_path, sizeof(b->link_path), "%s", link_path);
	}
	uint32_t f = 0;
	avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &f);
	f &= ~(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP); /* no console echo, no usleep on polling */
	avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &f);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), uart_out_hook, b);
	return 0;
}

static void check_baud(pty_bridge_t *b)
{
	struct termios t;
	if (tcgetattr(b->master, &t))
		return;
	long client = speed_to_baud(cfgetospeed(&t));
	long fw = pty_bridge_firmware_baud(b->avr);
	if (!client || !fw)
		return;
	double rel = (double)(client > fw ? client - fw : fw - client) / (double)fw;
	if (rel <= 0.05) { /* the UNO's own 115200 is 2.1 % off and works */
		b->mismatch_checks = 0;
		return;
	}
	/* Require the mismatch to persist across two checks: a client sets its speed just after open(). */
	if (client != b->last_client_baud || fw != b->last_fw_baud) {
		b->last_client_baud = client;
		b->last_fw_baud = fw;
		b->mismatch_checks = 0;
	}
	if (++b->mismatch_checks < 3)
		return;
	if (client != b->warned_client_baud || fw != b->warned_fw_baud) {
		fprintf(stderr, "vuno: warning: client opened %s at %ld baud but the firmware runs UART0 at %ld baud\n",
				b->slave_path, client, fw);
		b->warned_client_baud = client;
		b->warned_fw_baud = fw;
	}
}

void pty_bridge_channel_feed(pty_bridge_t *b)
{
	while (b->ch_in_head < b->ch_in_len && uart_line_room())
		uart_line_send(b->ch_in[b->ch_in_head++]);
	if (b->ch_in_head == b->ch_in_len)
		b->ch_in_head = b->ch_in_len = 0;
}

int pty_bridge_channel_send(pty_bridge_t *b, const uint8_t *p, size_t n)
{
	if (b->ch_in_head == b->ch_in_len)
		b->ch_in_head = b->ch_in_len = 0;
	if (b->ch_in_head > 0 && b->ch_in_len + n > sizeof(b->ch_in)) {
		memmove(b->ch_in, b->ch_in + b->ch_in_head, b->ch_in_len - b->ch_in_head);
		b->ch_in_len -= b->ch_in_head;
		b->ch_in_head = 0;
	}
	if (b->ch_in_len + n > sizeof(b->ch_in))
		return -1;
	memcpy(b->ch_in + b->ch_in_len, p, n);
	b->ch_in_len += n;
	pty_bridge_channel_feed(b);
	return 0;
}

void pty_bridge_service(pty_bridge_t *b)
{
	if (b->channel) {
		/* the pty is not the serial port now: nothing from it reaches the AVR, no client resets it */
		pty_bridge_channel_feed(b);
		return;
	}
	struct pollfd p = { .fd = b->master, .events = POLLIN | (b->out_len ? POLLOUT : 0) };
	if (poll(&p, 1, 0) < 0)
		return;
	/* POLLHUP on the master means no process holds the slave open. */
	int open_now = !(p.revents & POLLHUP);
	if (open_now != b->connected) {
		b->connected = open_now;
		/* What the AVR sent that no client read is dropped, so a client never reads stale output; what a
		 * client wrote goes on to the AVR (also bytes written right after an open that does not reset). */
		b->out_len = 0;
		b->mismatch_checks = 0;
		tcflush(b->master, TCOFLUSH);
		struct termios t;
		int hupcl = tcgetattr(b->master, &t) || (t.c_cflag & HUPCL);
		if (open_now) {
			/* HUPCL set since a close that kept DTR: a client we did not see (open and closed between two
			 * polls, e.g. `stty -F PORT hupcl`) closed with it, so DTR dropped then. */
			if (hupcl && !b->hupcl_at_close)
				b->dtr = 0;
			if (!b->dtr)
				b->dtr_rises++;   /* the open raises DTR: the UNO resets */
			b->dtr = 1;
		} else {
			b->hupcl_at_close = hupcl;
			if (hupcl)
				b->dtr = 0;       /* closed with HUPCL: DTR dropped, the next open resets */
		}
	}
	/* Bytes a client wrote reach the AVR even when it has closed the port since (a UART sends what it was
	 * given); a reset of the AVR (vuno.c) drops them. */
	if (p.revents & POLLIN) {
		if (b->in_head == b->in_len)
			b->in_head = b->in_len = 0;
		if (b->in_len < sizeof(b->in)) {
			ssize_t n = read(b->master, b->in + b->in_len, sizeof(b->in) - b->in_len);
			if (n > 0) {
				if (b->tap) {
					size_t room = sizeof(b->tap_in) - b->tap_in_len, k = (size_t)n < room ? (size_t)n : room;
					memcpy(b->tap_in + b->tap_in_len, b->in + b->in_len, k);
					b->tap_in_len += k;
					b->tap_dropped += (uint64_t)n - k;
				}
				b->in_len += (size_t)n;
				b->bytes_from_client += (uint64_t)n;
			}
		}
	}
	while (b->in_head < b->in_len && uart_line_room())
		uart_line_send(b->in[b->in_head++]);
	if (!b->connected)
		return;
	if (b->out_len) {
		ssize_t n = write(b->master, b->out, b->out_len);
		if (n > 0) {
			memmove(b->out, b->out + n, b->out_len - (size_t)n);
			b->out_len -= (size_t)n;
			b->bytes_to_client += (uint64_t)n;
		}
	}
	check_baud(b);
}

void pty_bridge_close(pty_bridge_t *b)
{
	if (b->link_path[0])
		unlink(b->link_path);
	if (b->master >= 0)
		close(b->master);
	b->master = -1;
}
