"""The pygame window of render_mode="human", and the lap-time caption it shares with sim.play.

pygame is an optional dependency (the `play` extra): it is imported only when a window opens or
keys are mapped, so the env itself runs without it.
"""
from gymnasium.error import DependencyNotInstalled

from sim.render import format_lap_time


def import_pygame():
    """The pygame module, or a one-line error that says how to install it."""
    try:
        import pygame
    except ImportError as error:
        raise DependencyNotInstalled(
            'playing or render_mode="human" needs pygame: pip install "dqn-racer[play]"') from error
    return pygame


def lap_caption(info, best_lap_time=None):
    """The window caption: the lap being driven, its time, the last lap's and the best lap's time
    (m.ss.t as on the HUD); `info` is the env's info dict."""
    words = [f"lap {info['lap'] + 1}", f"time {format_lap_time(info['lap_time'])}"]
    if info["lap"]:
        words.append(f"last lap {format_lap_time(info['last_lap_time'])}")
    if best_lap_time is not None:
        words.append(f"best lap {format_lap_time(best_lap_time)}")
    return "DQN Racer   " + "   ".join(words)


class Window:
    """A window of width x height pixels showing one (height, width, 3) uint8 frame per call,
    at most `fps` frames per second."""

    def __init__(self, width, height, fps):
        self.pygame = pygame = import_pygame()
        pygame.display.init()
        self.screen = pygame.display.set_mode((width, height))
        self.clock = pygame.time.Clock()
        self.fps = fps

    def show(self, frame, caption):
        pygame = self.pygame
        pygame.surfarray.blit_array(self.screen, frame.swapaxes(0, 1))  # pygame is (x, y)
        pygame.display.set_caption(caption)
        pygame.event.pump()  # keeps the window responsive to the window manager
        pygame.display.flip()
        self.clock.tick(self.fps)

    def close(self):
        self.pygame.display.quit()
