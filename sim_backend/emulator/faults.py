"""Fault injection for the emulated instruments (reliability tests of the drivers).

A :class:`FaultConfig` is attached to one server (``EmulatorConfig.awg_faults``,
``EmulatorConfig.scope_faults``, or at run time ``handle.awg.faults = ...``).
Everything is off by default. Assigning a new config re-arms its one-shot
faults.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class FaultConfig:
    """What goes wrong, and when.

    Attributes:
        reply_delay_s: delay before every reply is sent, s (0: none).
        drop_after_commands: close the connection abruptly right after the
            N-th program message received on this server since the config was
            set (one-shot: later connections work). None: never.
        inject_error: ``(code, message)`` queued once, as if the next program
            message had failed with it (e.g. ``(-300, "Device-specific error")``).
            The command itself still runs. None: never.
        truncate_next_block: the next binary block reply (``CURVe?``,
            ``WLISt:WAVeform:DATA?``) is cut to half its payload with no
            terminator; the header still announces the full length (one-shot).
    """

    reply_delay_s: float = 0.0
    drop_after_commands: int | None = None
    inject_error: tuple[int, str] | None = None
    truncate_next_block: bool = False

    def __post_init__(self) -> None:
        if self.reply_delay_s < 0:
            raise ValueError(f"reply_delay_s must be >= 0 s, got {self.reply_delay_s}")
        if self.drop_after_commands is not None and self.drop_after_commands < 1:
            raise ValueError(f"drop_after_commands must be >= 1, got {self.drop_after_commands}")


class FaultState:
    """The live state of a server's faults: which one-shots have fired, messages counted."""

    def __init__(self, config: FaultConfig):
        self.config = config
        self.messages = 0
        self.error_pending = config.inject_error is not None
        self.truncate_pending = config.truncate_next_block
        self.drop_pending = config.drop_after_commands is not None

    def count_message(self) -> bool:
        """Count one received message; True if the connection must now be dropped."""
        self.messages += 1
        if self.drop_pending and self.messages >= self.config.drop_after_commands:
            self.drop_pending = False
            return True
        return False

    def take_error(self) -> tuple[int, str] | None:
        """The injected error, once."""
        if self.error_pending:
            self.error_pending = False
            return self.config.inject_error
        return None

    def take_truncate(self) -> bool:
        """Whether to truncate this block reply (once)."""
        if self.truncate_pending:
            self.truncate_pending = False
            return True
        return False
