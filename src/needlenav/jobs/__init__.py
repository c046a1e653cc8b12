"""needlenav.jobs"""
